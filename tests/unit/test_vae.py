"""Depth VAE: shapes, frozen deterministic encoder, input validation, the shipped model, a short training."""

import numpy as np
import pytest
import torch

import common.sim  # noqa: F401  (selects EGL before mujoco loads)
from common.nets.vae import DepthEncoder, DepthVAE, default_vae_path, load_vae, save_checkpoint
from common.sim.camera import DEFAULT_DEPTH_SHAPE


@pytest.fixture(scope="module")
def encoder():
    torch.manual_seed(0)
    return DepthEncoder(DepthVAE())


def _depth(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((n, 1, 64, 112), dtype=np.float32)


def test_vae_shapes():
    model = DepthVAE()
    logits, mean, logvar = model(torch.from_numpy(_depth(4)))
    assert logits.shape == (4, 1, 64, 112)
    assert mean.shape == logvar.shape == (4, 64)
    recon = model.reconstruct(torch.from_numpy(_depth(2)))
    assert recon.shape == (2, 1, 64, 112) and 0.0 <= float(recon.min()) and float(recon.max()) <= 1.0


def test_encode_shapes_and_latent_size(encoder):
    assert encoder.latent_dim == 64 and encoder.depth_shape == (64, 112)
    one = encoder.encode(_depth(1)[0])  # (1, H, W)
    many = encoder.encode(_depth(5))
    assert one.shape == (1, 64) and many.shape == (5, 64)
    assert one.dtype == many.dtype == np.float32


def test_encode_is_deterministic_and_frozen(encoder):
    x = _depth(6, seed=1)
    np.testing.assert_array_equal(encoder.encode(x), encoder.encode(x))
    np.testing.assert_allclose(encoder.encode(x[2]), encoder.encode(x)[2:3], atol=1e-5)
    model = encoder._model
    assert not model.training
    assert not any(p.requires_grad for p in model.parameters())


@pytest.mark.parametrize(
    ("bad", "needle"),
    [
        (np.zeros((1, 1, 64, 112), np.float64), "float32"),
        (np.zeros((1, 1, 60, 106), np.float32), "(n, 1, 64, 112)"),
        (np.zeros((2, 64, 112), np.float32), "got (2, 64, 112)"),
        (np.zeros((64, 112), np.float32), "got (64, 112)"),
        (np.zeros((0, 1, 64, 112), np.float32), "got (0, 1, 64, 112)"),
        ([[0.0]], "numpy array"),
    ],
)
def test_encode_rejects_wrong_shape_or_dtype(encoder, bad, needle):
    with pytest.raises(ValueError, match="expected") as err:
        encoder.encode(bad)
    assert needle in str(err.value)


def test_depth_shape_must_be_a_multiple_of_16():
    with pytest.raises(ValueError, match="multiples of 16"):
        DepthVAE((60, 106))


def test_checkpoint_roundtrip(tmp_path):
    model = DepthVAE((32, 48), enc_channels=(8, 8, 16, 16), dec_channels=(16, 8, 8, 4))
    path = tmp_path / "v.pt"
    save_checkpoint(path, model, {"note": "test"})
    loaded, meta = load_vae(path)
    assert meta == {"note": "test"} and loaded.depth_shape == (32, 48) and not loaded.training
    x = np.random.default_rng(2).random((3, 1, 32, 48), dtype=np.float32)
    enc = DepthEncoder.load(path)
    ref = DepthEncoder(model).encode(x)
    np.testing.assert_allclose(enc.encode(x), ref, atol=2e-2 * max(1.0, float(np.abs(ref).max())))  # float16 storage
    with pytest.raises(FileNotFoundError, match="mac vae train"):
        load_vae(tmp_path / "missing.pt")


def test_shipped_model_matches_env_default():
    from common.sim.env import SqueezeDroneEnv

    path = default_vae_path()
    assert path == default_vae_path(DEFAULT_DEPTH_SHAPE) and path.is_file(), f"shipped VAE missing at {path}"
    assert path.stat().st_size < 5e6
    enc = DepthEncoder.load()
    assert enc.depth_shape == tuple(DEFAULT_DEPTH_SHAPE) and enc.latent_dim == 64
    assert path.with_suffix(".json").is_file()
    env = SqueezeDroneEnv()
    try:
        obs, _ = env.reset(seed=0)
        z = enc.encode(obs["depth"])
    finally:
        env.close()
    assert z.shape == (1, 64) and np.isfinite(z).all()
    np.testing.assert_array_equal(z, enc.encode(obs["depth"]))


def test_short_training_lowers_validation_loss():
    from common.nets.vae_train import collect_depth, train_vae

    depth, settings = collect_depth(320, seed=7, per_scene=8)
    assert depth.shape == (320, 1, 64, 112) and depth.dtype == np.float32
    assert 0.0 <= depth.min() and depth.max() <= 1.0 and settings["images"] == 320
    torch.set_num_threads(1)
    model, hist = train_vae(depth, epochs=2, per_scene=settings["per_scene"])
    assert hist["val_images"] == 32 and hist["train_images"] == 288  # 4 whole scenes held out
    assert hist["val_loss"][-1] < hist["initial_val_loss"]
    assert model.latent_dim == 64 and not model.training


def test_the_channels_last_encoder_gives_the_latents_of_the_plain_model():
    model, _ = load_vae()  # the shipped weights, NCHW as loaded
    x = _depth(5, seed=3)
    with torch.inference_mode():
        plain = model.encode_stats(torch.from_numpy(x))[0].numpy()
    enc = DepthEncoder(model)
    assert next(enc._model.encoder.parameters()).is_contiguous(memory_format=torch.channels_last)
    np.testing.assert_allclose(enc.encode(x), plain, atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(enc.encode(x[1]), plain[1:2], atol=1e-4, rtol=1e-4)
