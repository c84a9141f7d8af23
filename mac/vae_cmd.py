"""`mac vae collect | train | eval`: depth data sets from random scenes and poses, and the depth beta-VAE.

collect: one env; a new scene (env.reset with a seed derived from --seed) every --per-scene images;
for each image the drone pose is set directly (position in the hallway before or after the wall or
close to the gap, mostly facing +x, small roll and pitch, random squeeze angle), then the env's depth
camera renders it. Poses touching the scene, or with a frame that is almost all near zero, are redrawn.
train: beta-VAE on a collect file, the last scenes held out for validation, loss curves to TensorBoard
and a PNG. eval: reconstruction error from the mean latent, against the data's own mean image.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

import common.sim  # noqa: F401  (selects EGL before anything imports mujoco)
from common.sim.camera import DEFAULT_DEPTH_SHAPE

log = logging.getLogger("mac.vae")

app = typer.Typer(help="Depth VAE: collect depth images, train the beta-VAE, evaluate reconstructions.",
                  no_args_is_help=True)

REGIONS = ("before", "gap", "after")  # where the drone is put: before the wall, approaching the gap, past it
REGION_P = (0.55, 0.25, 0.20)
YAW_SPREAD = 0.35  # rad, std of the yaw jitter around +x
YAW_ANY_P = 0.15  # fraction of poses with any yaw
TILT_STD = 0.08  # rad, roll and pitch std (clipped at 3 std)
MAX_TRIES = 50  # poses drawn per image before giving up on a scene


def parse_shape(text: str) -> tuple[int, int]:
    """'64x112' -> (64, 112)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected HxW such as 64x112, got {text!r}") from None
    return h, w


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
                  progress: bool = True) -> tuple[np.ndarray, dict]:
    """n depth images (n, 1, H, W) float32 and the settings used; scene k is reset with seed (seed, k)."""
    from rich.progress import track

    from common.sim.env import SqueezeDroneEnv

    env = SqueezeDroneEnv(depth_shape=depth_shape)
    rng = np.random.default_rng(seed)
    out = np.empty((n, 1, *env.depth_shape), dtype=np.float32)
    counts = dict.fromkeys(REGIONS, 0)
    redrawn = 0
    t0 = time.perf_counter()
    for i in track(range(n), description="collecting depth", disable=not progress):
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
    """The `depth` array and settings of a collect file."""
    if not path.is_file():
        raise typer.BadParameter(f"no data file at {path}; make one with `mac vae collect`")
    with np.load(path) as f:
        depth = f["depth"]
        settings = json.loads(str(f["settings"])) if "settings" in f.files else {}
    if depth.dtype != np.float32 or depth.ndim != 4 or depth.shape[1] != 1:
        raise typer.BadParameter(f"{path}: expected depth (N, 1, H, W) float32, got {depth.shape} {depth.dtype}")
    return depth, settings


@app.command("collect")
def collect(
    images: Annotated[int, typer.Option("--images", "-n", help="Number of depth images.", min=1)] = 40000,
    seed: Annotated[int, typer.Option(help="Seed of scenes and poses (held-out data: a seed never trained on).")] = 0,
    out: Annotated[Path, typer.Option(help="Output .npz (depth (N, 1, H, W) float32 + settings).")] = Path(
        "data/vae-64x112.npz"),
    depth_shape: Annotated[str, typer.Option(help="Depth image shape HxW.")] = "64x112",
    per_scene: Annotated[int, typer.Option(help="Images per scene before the next scene is drawn.", min=1)] = 8,
) -> None:
    """Render depth images from randomized scenes and drone poses."""
    depth, settings = collect_depth(images, seed, parse_shape(depth_shape), per_scene)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, depth=depth, settings=np.array(json.dumps(settings)))
    typer.echo(f"wrote {out}: {images} images {depth.shape[2]}x{depth.shape[3]}, mean depth {depth.mean():.3f}, "
               f"{settings['redrawn']} poses redrawn, {settings['wall_s']:.1f} s")


def split_by_scene(n: int, per_scene: int, val_fraction: float) -> int:
    """Index where the held-out tail starts: the last scenes (never split inside a scene)."""
    scenes = math.ceil(n / per_scene)
    val_scenes = min(scenes - 1, max(1, round(val_fraction * scenes)))
    if val_scenes < 1:
        raise typer.BadParameter(f"need at least 2 scenes to hold one out, got {n} images of {per_scene} per scene")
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
              progress: bool = True):
    """Fit a DepthVAE; returns (model, history) with per-epoch train and held-out figures."""
    import torch
    from rich.progress import Progress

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
    with Progress(disable=not progress) as bar:
        task = bar.add_task("training VAE", total=epochs * steps_per_epoch)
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
                bar.advance(task)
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


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    _pyplot().close(fig)


def plot_history(history: dict, path: Path) -> None:
    """Loss curves (train, held out) and held-out MAE per epoch, as a PNG."""
    fig, (a, b) = _pyplot().subplots(1, 2, figsize=(10, 3.5))
    a.plot(history["epoch"], history["train_loss"], label="train")
    a.plot(history["epoch"], history["val_loss"], label="held out")
    a.set(xlabel="epoch", ylabel="loss per pixel (BCE + beta KL / pixels)", title="VAE loss")
    a.legend()
    b.plot(history["epoch"], history["val_mae"], color="C2")
    b.set(xlabel="epoch", ylabel="MAE (depth / 10 m)", title="held-out reconstruction MAE")
    _save(fig, path)


@app.command("train")
def train(
    data: Annotated[Path, typer.Option(help="A `mac vae collect` file.")] = Path("data/vae-64x112.npz"),
    out: Annotated[Path, typer.Option(help="Checkpoint to write; a .json card is written beside it.")] = Path(
        "data/vae-64x112.pt"),
    epochs: Annotated[int, typer.Option(help="Passes over the training images.", min=1)] = 12,
    beta: Annotated[float, typer.Option(help="KL weight: loss = (sum of pixel BCE + beta * KL) / pixels.")] = 0.5,
    batch_size: Annotated[int, typer.Option(help="Images per Adam step.", min=2)] = 32,
    lr: Annotated[float, typer.Option(help="Adam learning rate (cosine decay to 5 %).")] = 1e-3,
    val_fraction: Annotated[float, typer.Option(help="Fraction of scenes held out (the last ones).")] = 0.1,
    seed: Annotated[int, typer.Option(help="Seed of initialisation and batch order.")] = 0,
    log_dir: Annotated[Path | None, typer.Option(help="TensorBoard + loss PNG (default: <out>-logs/).")] = None,
    threads: Annotated[int, typer.Option(help="torch CPU threads.", min=1)] = 1,
) -> None:
    """Train the depth beta-VAE (64-d latent) and save state_dict + metadata."""
    import torch

    from common.nets.vae import DOWNSAMPLE, save_checkpoint

    torch.set_num_threads(threads)
    depth, settings = load_depth(data)
    if depth.shape[2] % DOWNSAMPLE or depth.shape[3] % DOWNSAMPLE:
        raise typer.BadParameter(f"{data} holds {depth.shape[2]}x{depth.shape[3]} images; the VAE needs multiples "
                                 f"of {DOWNSAMPLE} (collect with --depth-shape 64x112, say)")
    per_scene = int(settings.get("per_scene", 1))
    log_dir = log_dir or out.with_name(out.stem + "-logs")
    t0 = time.perf_counter()
    model, hist = train_vae(depth, epochs=epochs, beta=beta, per_scene=per_scene, val_fraction=val_fraction,
                            batch_size=batch_size, lr=lr, seed=seed, log_dir=log_dir)
    wall = time.perf_counter() - t0
    plot_history(hist, log_dir / "loss.png")
    command = (f"mac vae train --data {data} --out {out} --epochs {epochs} --beta {beta:g} --batch-size {batch_size} "
               f"--lr {lr:g} --val-fraction {val_fraction:g} --seed {seed} --log-dir {log_dir} --threads {threads}")
    meta = {
        "command": command, "depth_shape": list(depth.shape[2:]), "latent_dim": model.latent_dim,
        "beta": beta, "beta_higgins_normalised": beta * model.latent_dim / float(np.prod(depth.shape[2:])),
        "loss": "per pixel: mean BCE + beta * KL / pixels", "epochs": epochs, "batch_size": batch_size, "lr": lr,
        "seed": seed, "data": {"path": str(data), "images": len(depth), **settings},
        "train_images": hist["train_images"], "held_out_images": hist["val_images"],
        "held_out": {k: hist[f"val_{k}"][-1] for k in ("loss", "recon", "kl", "mae", "mse")},
        "initial_held_out_loss": hist["initial_val_loss"], "train_wall_s": round(wall, 1),
        "history": {k: [round(float(v), 6) for v in hist[k]] for k in ("train_loss", "val_loss", "val_mae")},
    }
    save_checkpoint(out, model, meta)
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    typer.echo(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): held-out MAE {meta['held_out']['mae']:.4f}, "
               f"loss {meta['held_out']['loss']:.4f}, {wall:.0f} s; curves in {log_dir}")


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


def plot_reconstructions(model, depth: np.ndarray, path: Path, count: int = 8) -> None:
    """PNG: inputs (left) beside their reconstructions (right), `count` images spread over the data."""
    import torch

    idx = np.linspace(0, len(depth) - 1, min(count, len(depth))).astype(int)
    recon = model.reconstruct(torch.from_numpy(depth[idx])).numpy()
    fig, axes = _pyplot().subplots(len(idx), 2, figsize=(6, 1.6 * len(idx)), squeeze=False)
    for row, (x, r) in enumerate(zip(depth[idx], recon, strict=True)):
        for ax, img, title in ((axes[row, 0], x, "input"), (axes[row, 1], r, "reconstruction")):
            ax.imshow(img[0], cmap="viridis", vmin=0.0, vmax=1.0)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(title)
    _save(fig, path)


@app.command("eval")
def eval_cmd(
    data: Annotated[Path, typer.Option(help="A `mac vae collect` file (use a seed not trained on).")],
    vae: Annotated[Path | None, typer.Option(help="Checkpoint (default: the shipped VAE of that shape).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the figures as one JSON object.")] = False,
    png: Annotated[Path | None, typer.Option(help="Write inputs beside reconstructions to this PNG.")] = None,
    threads: Annotated[int, typer.Option(help="torch CPU threads.", min=1)] = 1,
) -> None:
    """Reconstruction error from the mean latent, against the data's own mean image."""
    import torch

    from common.nets.vae import default_vae_path, load_vae

    torch.set_num_threads(threads)
    depth, _ = load_depth(data)
    path = vae or default_vae_path(depth.shape[2:])
    try:
        model, _ = load_vae(path)
    except (FileNotFoundError, ValueError) as err:
        raise typer.BadParameter(str(err), param_hint="--vae") from None
    if tuple(depth.shape[2:]) != model.depth_shape:
        raise typer.BadParameter(f"{data} holds {depth.shape[2]}x{depth.shape[3]} images but {path} expects "
                                 f"{model.depth_shape[0]}x{model.depth_shape[1]}")
    result = evaluate(model, depth)
    if png is not None:
        plot_reconstructions(model, depth, png)
    if as_json:
        typer.echo(json.dumps(result))
    else:
        typer.echo(f"{path}: {result['images']} images, MAE {result['mae']:.4f} (mean image: "
                   f"{result['baseline_mae']:.4f}), MSE {result['mse']:.5f}, latent {result['latent_dim']}")


if __name__ == "__main__":  # `python -m mac.vae_cmd ...` is `mac vae ...`
    logging.basicConfig(level="INFO", format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    app()
