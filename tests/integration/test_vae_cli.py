"""`mac vae collect | train | eval` through the Typer app, on a tiny budget."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import common.sim  # noqa: F401  (selects EGL before mujoco loads)
from mac.vae_cmd import app

runner = CliRunner()


def _run(*args: str) -> str:
    result = runner.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.output


@pytest.mark.slow
def test_collect_train_eval(tmp_path):
    data, ckpt = tmp_path / "d.npz", tmp_path / "v.pt"
    _run("collect", "--images", "48", "--seed", "3", "--out", str(data), "--per-scene", "8")
    with np.load(data) as f:
        assert f["depth"].shape == (48, 1, 64, 112) and f["depth"].dtype == np.float32
        settings = json.loads(str(f["settings"]))
    assert settings["seed"] == 3 and settings["depth_shape"] == [64, 112] and settings["scenes"] == 6

    _run("train", "--data", str(data), "--out", str(ckpt), "--epochs", "1", "--batch-size", "16")
    card = json.loads(ckpt.with_suffix(".json").read_text())
    assert card["epochs"] == 1 and card["data"]["images"] == 48 and card["depth_shape"] == [64, 112]
    assert (tmp_path / "v-logs" / "loss.png").is_file()

    png = tmp_path / "recon.png"
    out = _run("eval", "--data", str(data), "--vae", str(ckpt), "--json", "--png", str(png))
    figures = json.loads(out.strip().splitlines()[-1])
    assert set(figures) >= {"mae", "mse", "latent_dim", "images", "baseline_mae"}
    assert figures["images"] == 48 and figures["latent_dim"] == 64 and png.is_file()


def test_eval_defaults_to_the_shipped_vae(tmp_path):
    data = tmp_path / "d.npz"
    _run("collect", "--images", "32", "--seed", "11", "--out", str(data))
    figures = json.loads(_run("eval", "--data", str(data), "--json").strip().splitlines()[-1])
    assert figures["images"] == 32 and figures["latent_dim"] == 64
    assert figures["mae"] < 0.5 * figures["baseline_mae"]


def test_bad_depth_shape_option(tmp_path):
    result = runner.invoke(app, ["collect", "--images", "2", "--out", str(tmp_path / "x.npz"), "--depth-shape", "64"])
    assert result.exit_code != 0 and "HxW" in result.output
