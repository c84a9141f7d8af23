"""`mac vae collect | train | eval`: depth data sets from random scenes and poses, and the depth beta-VAE.

collect: depth images from randomized scenes and drone poses to an .npz. train: beta-VAE on a collect
file, the last scenes held out for validation, loss curves to TensorBoard and a PNG. eval:
reconstruction error from the mean latent, against the data's own mean image. The work is done by
common.nets.vae_train; this module parses options, prints and plots.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

import common.sim  # noqa: F401  (selects EGL before anything imports mujoco)
from common.nets.vae_train import DepthDataError, collect_depth, evaluate, load_depth, train_vae

app = typer.Typer(help="Depth VAE: collect depth images, train the beta-VAE, evaluate reconstructions.",
                  no_args_is_help=True)


def parse_shape(text: str) -> tuple[int, int]:
    """'64x112' -> (64, 112)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected HxW such as 64x112, got {text!r}") from None
    return h, w


@contextmanager
def _progress_bar(description: str, *columns) -> Iterator[Callable[[int, int], None]]:
    """A rich progress bar as a `progress(done, total)` callback; it shows from the first call (work begun) on."""
    from rich.progress import Progress

    bar, task = Progress(*columns), None

    def update(done: int, total: int) -> None:
        nonlocal task
        if task is None:
            bar.start()
            task = bar.add_task(description, total=total)
        bar.update(task, completed=done)

    try:
        yield update
    finally:
        if task is not None:
            bar.stop()


def _load_depth(path: Path) -> tuple[np.ndarray, dict]:
    try:
        return load_depth(path)
    except DepthDataError as err:
        raise typer.BadParameter(str(err)) from None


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
    from rich.progress import Progress, TimeRemainingColumn

    shape = parse_shape(depth_shape)
    # the columns of rich's track(): the elapsed time stays once done
    with _progress_bar("collecting depth", *Progress.get_default_columns()[:-1],
                       TimeRemainingColumn(elapsed_when_finished=True)) as progress:
        depth, settings = collect_depth(images, seed, shape, per_scene, progress=progress)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, depth=depth, settings=np.array(json.dumps(settings)))
    typer.echo(f"wrote {out}: {images} images {depth.shape[2]}x{depth.shape[3]}, mean depth {depth.mean():.3f}, "
               f"{settings['redrawn']} poses redrawn, {settings['wall_s']:.1f} s")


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
    depth, settings = _load_depth(data)
    if depth.shape[2] % DOWNSAMPLE or depth.shape[3] % DOWNSAMPLE:
        raise typer.BadParameter(f"{data} holds {depth.shape[2]}x{depth.shape[3]} images; the VAE needs multiples "
                                 f"of {DOWNSAMPLE} (collect with --depth-shape 64x112, say)")
    per_scene = int(settings.get("per_scene", 1))
    log_dir = log_dir or out.with_name(out.stem + "-logs")
    t0 = time.perf_counter()
    try:
        with _progress_bar("training VAE") as progress:
            model, hist = train_vae(depth, epochs=epochs, beta=beta, per_scene=per_scene, val_fraction=val_fraction,
                                    batch_size=batch_size, lr=lr, seed=seed, log_dir=log_dir, progress=progress)
    except DepthDataError as err:
        raise typer.BadParameter(str(err)) from None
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
    depth, _ = _load_depth(data)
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
