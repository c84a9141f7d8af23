"""The hallway scene: a pure, seeded generator plus the code that moves the model's geoms to match.

The hallway runs along +x. A wall across it at `wall_x` has one rectangular gap; columns and boxes
stand before and after the wall; a target person (a capsule) waits at the far end. Every episode
draws a new `Scene` from the episode's random generator; `apply_scene` moves the preallocated geoms
of the compiled model (no XML recompile per episode).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_OBSTACLES = 6  # preallocated geoms: columns and boxes
_PARKED = np.array([0.0, 0.0, -50.0])  # where unused obstacles wait, far below the floor


@dataclass(frozen=True)
class SceneParams:
    """Hallway dimensions and randomisation ranges (metres)."""

    length: float = 12.0
    half_width: float = 1.5
    height: float = 2.6
    wall_x: float = 6.0
    wall_half_thickness: float = 0.05
    gap_width: tuple[float, float] = (0.50, 0.50)  # (min, max); equal = fixed size
    gap_height: tuple[float, float] = (0.50, 0.50)
    gap_lateral: float = 0.8  # |y| of the gap centre at most
    gap_lateral_min: float = 0.0  # |y| of the gap centre at least (> 0: gaps off the hallway's middle only)
    gap_z: tuple[float, float] = (0.9, 1.6)
    obstacles_before: tuple[int, int] = (1, 3)
    obstacles_after: tuple[int, int] = (0, 2)
    route_clearance: float = 0.45  # obstacles keep this far from the straight route (m)
    start_x: float = 1.0
    start_jitter: tuple[float, float, float, float] = (0.2, 0.3, 0.2, 0.2)  # x, y, z, yaw
    start_z: float = 1.2
    person_x: tuple[float, float] = (10.3, 11.2)
    person_lateral: float = 1.0
    person_radius: float = 0.2
    person_half_length: float = 0.65


@dataclass(frozen=True)
class Obstacle:
    kind: str  # "column" (floor to ceiling cylinder) or "box" (on the floor)
    pos: tuple[float, float, float]
    size: tuple[float, float, float]  # MuJoCo geom size


@dataclass(frozen=True)
class Scene:
    gap_center: tuple[float, float, float]  # (x, y, z) of the gap's centre
    gap_size: tuple[float, float]  # (width, height)
    obstacles: tuple[Obstacle, ...]
    person_pos: tuple[float, float, float]
    start_pos: tuple[float, float, float]
    start_yaw: float


def generate_scene(rng: np.random.Generator, p: SceneParams) -> Scene:
    """Draw a random scene. Pure: the same generator state gives the same scene."""
    gw = float(rng.uniform(*p.gap_width))
    gh = float(rng.uniform(*p.gap_height))
    if p.gap_lateral_min > 0.0:  # |y| in [min, max], either side; one draw, as below
        u = float(rng.uniform(-1.0, 1.0))
        gy = math.copysign(p.gap_lateral_min + abs(u) * (p.gap_lateral - p.gap_lateral_min), u)
    else:
        gy = float(rng.uniform(-p.gap_lateral, p.gap_lateral))
    gz = float(rng.uniform(*p.gap_z))
    gap = (p.wall_x, gy, gz)
    jx, jy, jz, jyaw = p.start_jitter
    start = (
        p.start_x + float(rng.uniform(-jx, jx)),
        float(rng.uniform(-jy, jy)),
        p.start_z + float(rng.uniform(-jz, jz)),
    )
    yaw = float(rng.uniform(-jyaw, jyaw))
    person = (float(rng.uniform(*p.person_x)), float(rng.uniform(-p.person_lateral, p.person_lateral)), 0.0)
    obstacles: list[Obstacle] = []
    segments = [
        ((start[0], start[1]), (gap[0], gap[1]), (start[0] + 1.0, p.wall_x - 1.0), p.obstacles_before),
        ((gap[0], gap[1]), (person[0], person[1]), (p.wall_x + 1.0, person[0] - 1.0), p.obstacles_after),
    ]
    for a, b, (x_lo, x_hi), (n_lo, n_hi) in segments:
        n = int(rng.integers(n_lo, n_hi + 1))
        for _ in range(n):
            ob = _place_obstacle(rng, p, a, b, x_lo, x_hi)
            if ob is not None:
                obstacles.append(ob)
    return Scene(gap, (gw, gh), tuple(obstacles[:MAX_OBSTACLES]), person, start, yaw)


def _place_obstacle(rng, p: SceneParams, a, b, x_lo: float, x_hi: float) -> Obstacle | None:
    if x_hi <= x_lo:
        return None
    for _ in range(20):  # rejection sampling; give up quietly if the hallway is too crowded
        kind = "column" if rng.random() < 0.5 else "box"
        x = float(rng.uniform(x_lo, x_hi))
        y = float(rng.uniform(-p.half_width + 0.2, p.half_width - 0.2))
        if kind == "column":
            r = float(rng.uniform(0.08, 0.2))
            size, reach = (r, p.height / 2, 0.0), r
            pos = (x, y, p.height / 2)
        else:
            hx, hy, hz = (float(v) for v in rng.uniform((0.1, 0.1, 0.2), (0.3, 0.3, 0.6)))
            size, reach = (hx, hy, hz), float(np.hypot(hx, hy))
            pos = (x, y, hz)
        if _dist_to_segment((x, y), a, b) >= reach + p.route_clearance:
            return Obstacle(kind, pos, size)
    return None


def _dist_to_segment(q, a, b) -> float:
    q, a, b = np.asarray(q), np.asarray(a), np.asarray(b)
    ab = b - a
    t = float(np.clip(np.dot(q - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(q - (a + t * ab)))


def scene_mjcf(p: SceneParams) -> str:
    """Static worldbody MJCF: hallway, the four wall blocks around the gap, obstacle slots, person."""
    L, W, H = p.length, p.half_width, p.height
    t = p.wall_half_thickness
    big = 2.0  # wall blocks are large boxes moved around the gap, so the gap needs no resizing
    s = 'contype="0" conaffinity="1"'
    parts = [
        f'<geom name="floor" type="plane" size="{L} {W + 1} 0.1" pos="{L / 2} 0 0" material="floor" {s}/>',
        f'<geom name="ceiling" type="box" size="{L / 2 + 1} {W + 0.1} 0.05" pos="{L / 2} 0 {H + 0.05}" '
        f'rgba="0.8 0.8 0.8 1" {s}/>',
        f'<geom name="wall_left" type="box" size="{L / 2 + 1} 0.05 {H / 2}" pos="{L / 2} {W + 0.05} {H / 2}" '
        f'rgba="0.7 0.72 0.75 1" {s}/>',
        f'<geom name="wall_right" type="box" size="{L / 2 + 1} 0.05 {H / 2}" pos="{L / 2} {-W - 0.05} {H / 2}" '
        f'rgba="0.7 0.72 0.75 1" {s}/>',
    ]
    # Movable parts are mocap bodies: reset moves them through MjData (no recompile), and their
    # bounding volumes move with them, which geoms moved inside the world body would not do.
    for name in ("gapwall_left", "gapwall_right", "gapwall_below", "gapwall_above"):
        parts.append(_mocap(name, f'type="box" size="{t} {big} {big}" rgba="0.55 0.45 0.4 1" {s}'))
    for i in range(MAX_OBSTACLES):
        parts.append(_mocap(f"column_{i}", f'type="cylinder" size="0.1 {H / 2}" rgba="0.4 0.6 0.4 1" {s}'))
        parts.append(_mocap(f"box_{i}", f'type="box" size="0.2 0.2 0.3" rgba="0.6 0.5 0.3 1" {s}'))
    parts.append(
        _mocap("person", f'type="capsule" size="{p.person_radius} {p.person_half_length}" '
               'rgba="0.9 0.2 0.2 1" contype="0" conaffinity="0"')
    )
    return "\n    ".join(parts)


def _mocap(name: str, geom_attrs: str) -> str:
    return f'<body name="{name}" mocap="true" pos="0 0 -50"><geom name="{name}" {geom_attrs}/></body>'


class SceneBodies:
    """The scene's movable mocap bodies in a compiled model, and the code that moves them."""

    def __init__(self, model, p: SceneParams):
        import mujoco

        def ids(name: str) -> tuple[int, int, int]:
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
            return int(model.body_mocapid[body]), geom, int(model.body_bvhadr[body])

        self.params = p
        self.gap = [ids(n) for n in ("gapwall_left", "gapwall_right", "gapwall_below", "gapwall_above")]
        self.columns = [ids(f"column_{i}") for i in range(MAX_OBSTACLES)]
        self.boxes = [ids(f"box_{i}") for i in range(MAX_OBSTACLES)]
        self.person = ids("person")

    def apply(self, model, data, scene: Scene) -> None:
        """Move bodies to match `scene` (after mj_resetData); obstacle sizes change in the model."""
        p = self.params
        x, y, z = scene.gap_center
        gw, gh = scene.gap_size
        big = float(model.geom_size[self.gap[0][1]][1])
        pos = data.mocap_pos
        pos[self.gap[0][0]] = (x, y + gw / 2 + big, p.height / 2)
        pos[self.gap[1][0]] = (x, y - gw / 2 - big, p.height / 2)
        pos[self.gap[2][0]] = (x, y, z - gh / 2 - big)
        pos[self.gap[3][0]] = (x, y, z + gh / 2 + big)
        for mocap, _, _ in self.columns + self.boxes:
            pos[mocap] = _PARKED
        n_col = n_box = 0
        for ob in scene.obstacles:
            if ob.kind == "column":
                (mocap, geom, bvh), n_col = self.columns[n_col], n_col + 1
            else:
                (mocap, geom, bvh), n_box = self.boxes[n_box], n_box + 1
            pos[mocap] = ob.pos
            _resize(model, geom, bvh, ob.size, ob.kind)
        px, py, _ = scene.person_pos
        pos[self.person[0]] = (px, py, p.person_radius + p.person_half_length)


def _resize(model, g: int, bvh: int, size, kind: str) -> None:
    """Resize a one-geom body's geom and keep its bounding volumes (sphere, box, BVH node) in sync."""
    model.geom_size[g] = size
    if kind == "column":
        r, h = size[0], size[1]
        model.geom_rbound[g] = float(np.hypot(r, h))
        aabb = (0, 0, 0, r, r, h)
    else:
        model.geom_rbound[g] = float(np.linalg.norm(size))
        aabb = (0, 0, 0, *size)
    model.geom_aabb[g] = aabb
    if bvh >= 0:
        model.bvh_aabb[bvh] = aabb
