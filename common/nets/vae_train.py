"""Depth data and training for the depth beta-VAE: random poses, collection, the held-out split, training, evaluation.

Library code behind `mac vae collect | train | eval` (no I/O beyond reading a collect file and the
optional TensorBoard log). Collection uses one env; a new scene (env.reset with a seed derived from
`seed`) every `per_scene` images; for each image the drone pose is set directly (position in the
hallway before or after the wall or close to the gap, mostly facing +x, small roll and pitch, random
squeeze angle), then the env's depth camera renders it. Poses touching the scene, or with a frame
that is almost all near zero, are redrawn. Training fits a beta-VAE with the last scenes held out
for validation; evaluation is the reconstruction error from the mean latent, against the data's own
mean image. `progress(done, total)`, where given, is called as images are rendered or steps taken.

Calling example::

    depth, settings = collect_depth(40000, seed=0, per_scene=8)   # (N, 1, 64, 112) float32, dict
    model, history = train_vae(depth, epochs=12, per_scene=settings["per_scene"], log_dir=Path("logs"))
    figures = evaluate(model, load_depth(Path("data/vae-held-out.npz"))[0])  # {"mae", "mse", "baseline_mae", ...}
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

import common.sim  # noqa: F401  (selects EGL before anything imports mujoco)
from common.sim.camera import DEFAULT_DEPTH_SHAPE

log = logging.getLogger(__name__)

ProgressFn = Callable[[int, int], None]  # progress(done, total)

REGIONS = ("before", "gap", "after")  # where the drone is put: before the wall, approaching the gap, past it
REGION_P = (0.55, 0.25, 0.20)
YAW_SPREAD = 0.35  # rad, std of the yaw jitter around +x
YAW_ANY_P = 0.15  # fraction of poses with any yaw
TILT_STD = 0.08  # rad, roll and pitch std (clipped at 3 std)
MAX_TRIES = 50  # poses drawn per image before giving up on a scene


class DepthDataError(ValueError):
    """A collect file, or a data set too small to split, that cannot be used."""


def _no_progress(done: int, total: int) -> None:
    pass


def _quat(yaw: float, pitch: float, roll: float) -> tuple[float, float, float, float]:
    """MuJoCo (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return (cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr, sy * cp * cr - cy * sp * sr)


def sample_pose(rng: np.random.Generator, env) -> tuple[np.ndarray, np.ndarray, float, str]:
    """Random (position, quaternion, xi in rad, region) for the env's current scene."""
    p, scene = env.scene_params, env.scene
    region = REGIONS[int(rng.choice(len(REGIONS), p=REGION_P))]
    y = rng.uniform(-p.half_width + 0.2, p.half_width - 0.2)
    z = rng.uniform(0.25, p.height - 0.25)
    if region == "before":
        x = rng.uniform(0.2, p.wall_x - 0.25)
    elif region == "after":
        x = rng.uniform(p.wall_x + 0.25, p.length - 0.3)
    else:  # lined up with the gap, from 2.5 m away to inside it
        gx, gy, gz = scene.gap_center
        x = gx - rng.uniform(0.0, 2.5)
        y = gy + rng.normal(0.0, 0.3)
        z = gz + rng.normal(0.0, 0.25)
    yaw = rng.uniform(-math.pi, math.pi) if rng.random() < YAW_ANY_P else rng.normal(0.0, YAW_SPREAD)
    pitch, roll = np.clip(rng.normal(0.0, TILT_STD, 2), -3 * TILT_STD, 3 * TILT_STD)
    xi = 0.0 if env.fixed else float(rng.uniform(0.0, env.drone.xi_max))
    return np.array([x, y, z]), np.array(_quat(float(yaw), float(pitch), float(roll))), xi, region


def _place(env, pos: np.ndarray, quat: np.ndarray, xi: float) -> bool:
    """Put the drone at a pose (arms at xi) and run mj_forward; False if it touches the scene."""
    import mujoco

    d = env.data
    d.qpos[0:3], d.qpos[3:7] = pos, quat
    d.qvel[:] = 0.0
    if not env.fixed:
        for name in ("fl", "fr", "rl", "rr"):
            d.joint(f"arm_{name}").qpos = xi
    mujoco.mj_forward(env.model, d)
    return not (d.ncon and env.drone_geoms[d.contact.geom[: d.ncon]].any())


def collect_depth(n: int, seed: int, depth_shape: tuple[int, int] = DEFAULT_DEPTH_SHAPE, per_scene: int = 8,
                  progress: ProgressFn | None = None) -> tuple[np.ndarray, dict]:
    """n depth images (n, 1, H, W) float32 and the settings used; scene k is reset with seed (seed, k)."""
    from common.sim.env import SqueezeDroneEnv

    env = SqueezeDroneEnv(depth_shape=depth_shape)
    rng = np.random.default_rng(seed)
    out = np.empty((n, 1, *env.depth_shape), dtype=np.float32)
    counts = dict.fromkeys(REGIONS, 0)
    redrawn = 0
    t0 = time.perf_counter()
    report = progress or _no_progress
    report(0, n)
    for i in range(n):
        if i % per_scene == 0:
            scene_seed = int(np.random.SeedSequence((seed, i // per_scene)).generate_state(1)[0])
            env.reset(seed=scene_seed)
        for _ in range(MAX_TRIES):
            pos, quat, xi, region = sample_pose(rng, env)
            if _place(env, pos, quat, xi):
                depth = env.render_depth()
                if np.median(depth) > 0.005:  # not pressed against a surface or inside the person
                    break
            redrawn += 1
        else:
            raise RuntimeError(f"no free pose in {MAX_TRIES} tries in scene {i // per_scene} of seed {seed}")
        out[i] = depth
        counts[region] += 1
        report(i + 1, n)
    env.close()
    wall = time.perf_counter() - t0
    settings = {
        "images": n, "seed": seed, "depth_shape": list(env.depth_shape), "per_scene": per_scene,
        "scenes": math.ceil(n / per_scene), "max_depth_m": env.max_depth, "morphology": env.morphology,
        "region_p": dict(zip(REGIONS, REGION_P, strict=True)), "regions": counts, "redrawn": redrawn,
        "yaw_spread": YAW_SPREAD, "yaw_any_p": YAW_ANY_P, "tilt_std": TILT_STD, "wall_s": round(wall, 2),
    }
    log.info("collected %d images in %.1f s (%.2f ms each, %d poses redrawn)", n, wall, 1e3 * wall / n, redrawn)
    return out, settings


def load_depth(path: Path) -> tuple[np.ndarray, dict]:
    """The `depth` array and settings of a collect file; DepthDataError if it is missing or not one."""
    if not path.is_file():
        raise DepthDataError(f"no data file at {path}; make one with `mac vae collect`")
    with np.load(path) as f:
        depth = f["depth"]
        settings = json.loads(str(f["settings"])) if "settings" in f.files else {}
    if depth.dtype != np.float32 or depth.ndim != 4 or depth.shape[1] != 1:
        raise DepthDataError(f"{path}: expected depth (N, 1, H, W) float32, got {depth.shape} {depth.dtype}")
    return depth, settings


def split_by_scene(n: int, per_scene: int, val_fraction: float) -> int:
    """Index where the held-out tail starts: the last scenes (never split inside a scene); DepthDataError if one."""
    scenes = math.ceil(n / per_scene)
    val_scenes = min(scenes - 1, max(1, round(val_fraction * scenes)))
    if val_scenes < 1:
        raise DepthDataError(f"need at least 2 scenes to hold one out, got {n} images of {per_scene} per scene")
    return (scenes - val_scenes) * per_scene


def _validate(model, val, beta: float, batch: int = 512) -> dict:
    """Held-out loss terms and errors, reconstructing from the mean latent."""
    import torch

    from common.nets.vae import vae_loss

    model.eval()
    sums = dict.fromkeys(("loss", "recon", "kl", "mae", "mse"), 0.0)
    with torch.inference_mode():
        for i in range(0, len(val), batch):
            x = val[i : i + batch]
            mean, logvar = model.encode_stats(x)
            logits = model.decode_logits(mean)
            loss, recon, kl = vae_loss(logits, x, mean, logvar, beta)
            err = torch.sigmoid(logits) - x
            for k, v in (("loss", loss), ("recon", recon), ("kl", kl), ("mae", err.abs().mean()),
                         ("mse", err.pow(2).mean())):
                sums[k] += float(v) * len(x)
    model.train()
    return {k: v / len(val) for k, v in sums.items()}


def train_vae(depth: np.ndarray, *, epochs: int, beta: float = 0.5, per_scene: int = 8, val_fraction: float = 0.1,
              batch_size: int = 32, lr: float = 1e-3, seed: int = 0, log_dir: Path | None = None,
              progress: ProgressFn | None = None):
    """Fit a DepthVAE; returns (model, history) with per-epoch train and held-out figures."""
    import torch

    from common.nets.vae import DepthVAE, vae_loss

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    cut = split_by_scene(len(depth), per_scene, val_fraction)
    data = torch.from_numpy(depth)
    train, val = data[:cut], data[cut:]
    model = DepthVAE(depth.shape[2:]).to(memory_format=torch.channels_last)  # ~25 % faster convs on CPU
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    steps_per_epoch = max(1, len(train) // batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs * steps_per_epoch, eta_min=lr * 0.05)
    writer = None
    if log_dir is not None:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(log_dir))
    history = {"epoch": [], "train_loss": [], "val_loss": [], "val_recon": [], "val_kl": [], "val_mae": [],
               "val_mse": [], "wall_s": []}
    first = _validate(model, val, beta)
    log.info("train %d images, held out %d (last %d scenes); initial val loss %.4f",
             len(train), len(val), math.ceil(len(val) / per_scene), first["loss"])
    t0, step = time.perf_counter(), 0
    report = progress or _no_progress
    report(0, epochs * steps_per_epoch)
    for epoch in range(1, epochs + 1):
        order = torch.from_numpy(rng.permutation(len(train)))
        total = 0.0
        for b in range(steps_per_epoch):
            x = train[order[b * batch_size : (b + 1) * batch_size]].contiguous(memory_format=torch.channels_last)
            logits, mean, logvar = model(x)
            loss, recon, kl = vae_loss(logits, x, mean, logvar, beta)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            total += loss.item()
            if writer is not None and step % 25 == 0:
                writer.add_scalar("losses/train", loss.item(), step)
                writer.add_scalar("losses/train_recon", recon.item(), step)
                writer.add_scalar("losses/train_kl", kl.item(), step)
            report(step, epochs * steps_per_epoch)
        v = _validate(model, val, beta)
        for k, val_k in (("epoch", epoch), ("train_loss", total / steps_per_epoch), ("val_loss", v["loss"]),
                         ("val_recon", v["recon"]), ("val_kl", v["kl"]), ("val_mae", v["mae"]),
                         ("val_mse", v["mse"]), ("wall_s", time.perf_counter() - t0)):
            history[k].append(val_k)
        if writer is not None:
            for k in ("loss", "recon", "kl", "mae", "mse"):
                writer.add_scalar(f"val/{k}", v[k], step)
            writer.add_scalar("charts/lr", sched.get_last_lr()[0], step)
        log.info("epoch %d/%d: train loss %.4f, val loss %.4f (recon %.4f, KL %.1f nats), val MAE %.4f",
                 epoch, epochs, history["train_loss"][-1], v["loss"], v["recon"], v["kl"], v["mae"])
    if writer is not None:
        writer.close()
    history["initial_val_loss"] = first["loss"]
    history["train_images"], history["val_images"] = len(train), len(val)
    return model.eval(), history


def evaluate(model, depth: np.ndarray, batch: int = 512) -> dict:
    """MAE / MSE of mean-latent reconstructions, and the MAE of the data's own per-pixel mean image."""
    import torch

    mean_img = depth.mean(axis=0, keepdims=True)
    abs_sum = sq_sum = base_sum = 0.0
    for i in range(0, len(depth), batch):
        x = depth[i : i + batch]
        err = model.reconstruct(torch.from_numpy(x)).numpy() - x
        abs_sum += float(np.abs(err).sum())
        sq_sum += float((err**2).sum())
        base_sum += float(np.abs(x - mean_img).sum())
    pixels = float(depth.size)
    return {"mae": abs_sum / pixels, "mse": sq_sum / pixels, "baseline_mae": base_sum / pixels,
            "latent_dim": model.latent_dim, "images": len(depth)}
