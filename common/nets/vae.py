"""Depth beta-VAE (ResNet-8-like ELU encoder, sigmoid decoder) and the frozen encoder the actors use.

The encoder follows NTNU's Aerial Gym depth VAE in spirit, sized for 64 x 112 on one CPU thread: a
5 x 5 stride-2 convolution, three stride-2 residual blocks (ELU, 1 x 1 stride-2 skips), then one
linear layer to the mean and log-variance of a 64-d Gaussian. The decoder mirrors it with transposed
convolutions and ends in a sigmoid (it outputs logits; `reconstruct` applies the sigmoid).

Calling loop of an actor::

    enc = DepthEncoder.load()              # the shipped models/vae-64x112.pt, frozen, eval mode
    z = enc.encode(obs["depth"])           # (1, 64) float32, the posterior mean
    policy_in = np.concatenate([z[0], obs["xi"]])
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.sim.registration import DEFAULT_DEPTH_SHAPE

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "mac-depth-vae/1"
LATENT_DIM = 64
ENC_CHANNELS = (32, 32, 64, 128)  # stem, then one stride-2 residual block per further entry
DEC_CHANNELS = (128, 64, 32, 16)
DOWNSAMPLE = 2 ** len(ENC_CHANNELS)  # total stride of the encoder (and upsampling of the decoder)


def default_vae_path(depth_shape: Sequence[int] = DEFAULT_DEPTH_SHAPE) -> Path:
    """The shipped VAE for a depth shape: `<repo>/models/vae-<H>x<W>.pt`."""
    h, w = (int(v) for v in depth_shape)
    return Path(__file__).resolve().parents[2] / "models" / f"vae-{h}x{w}.pt"


class _ResBlock(nn.Module):
    """Pre-activation residual block that halves the resolution (ResNet-8 / DroNet style, ELU)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv2d(c_in, c_out, 1, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.skip(x) + self.conv2(F.elu(self.conv1(F.elu(x))))


class DepthVAE(nn.Module):
    """beta-VAE on (n, 1, H, W) depth in [0, 1]; H and W must be multiples of 16."""

    def __init__(
        self,
        depth_shape: Sequence[int] = DEFAULT_DEPTH_SHAPE,
        latent_dim: int = LATENT_DIM,
        enc_channels: Sequence[int] = ENC_CHANNELS,
        dec_channels: Sequence[int] = DEC_CHANNELS,
    ):
        super().__init__()
        h, w = (int(v) for v in depth_shape)
        down = 2 ** len(enc_channels)
        if h % down or w % down or h < down or w < down:
            raise ValueError(f"depth_shape must be positive multiples of {down}, got {(h, w)}")
        if len(dec_channels) != len(enc_channels):
            raise ValueError(f"dec_channels needs {len(enc_channels)} entries (one per upsampling), got {dec_channels}")
        self.depth_shape = (h, w)
        self.latent_dim = int(latent_dim)
        self.enc_channels = tuple(int(c) for c in enc_channels)
        self.dec_channels = tuple(int(c) for c in dec_channels)
        self._grid = (h // down, w // down)

        blocks: list[nn.Module] = [nn.Conv2d(1, self.enc_channels[0], 5, stride=2, padding=2)]
        for c_in, c_out in zip(self.enc_channels[:-1], self.enc_channels[1:], strict=True):
            blocks.append(_ResBlock(c_in, c_out))
        blocks += [nn.ELU(), nn.Flatten()]
        self.encoder = nn.Sequential(*blocks)
        flat = self.enc_channels[-1] * self._grid[0] * self._grid[1]
        self.to_stats = nn.Linear(flat, 2 * self.latent_dim)

        c0 = self.dec_channels[0]
        layers: list[nn.Module] = [nn.Linear(self.latent_dim, c0 * self._grid[0] * self._grid[1]), nn.ELU(),
                                   nn.Unflatten(1, (c0, *self._grid))]
        for c_in, c_out in zip(self.dec_channels, (*self.dec_channels[1:], 1), strict=True):
            layers.append(nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1))
            if c_out != 1:
                layers.append(nn.ELU())
        self.decoder = nn.Sequential(*layers)

    def config(self) -> dict:
        """Constructor arguments, stored in checkpoints."""
        return {"depth_shape": list(self.depth_shape), "latent_dim": self.latent_dim,
                "enc_channels": list(self.enc_channels), "dec_channels": list(self.dec_channels)}

    def encode_stats(self, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log-variance) of the posterior, each (n, latent_dim)."""
        stats = self.to_stats(self.encoder(depth))
        mean, logvar = stats.chunk(2, dim=1)
        return mean, logvar.clamp(-12.0, 8.0)

    def decode_logits(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z)

    def forward(self, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sampled reconstruction logits, mean, log-variance (training path)."""
        mean, logvar = self.encode_stats(depth)
        z = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar)
        return self.decode_logits(z), mean, logvar

    @torch.inference_mode()
    def reconstruct(self, depth: torch.Tensor) -> torch.Tensor:
        """Reconstruction in [0, 1] from the posterior mean (no sampling)."""
        mean, _ = self.encode_stats(depth)
        return torch.sigmoid(self.decode_logits(mean))


def vae_loss(logits: torch.Tensor, target: torch.Tensor, mean: torch.Tensor, logvar: torch.Tensor,
             beta: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(loss, reconstruction, KL), all per pixel and averaged over the batch.

    loss = (sum of per-pixel BCE + beta * KL) / pixels, i.e. beta weighs the KL (nats per image)
    against the reconstruction of one pixel. Higgins' normalised beta is beta * latent_dim / pixels.
    """
    pixels = target[0].numel()
    recon = F.binary_cross_entropy_with_logits(logits, target, reduction="mean")
    kl = -0.5 * torch.mean(torch.sum(1.0 + logvar - mean.pow(2) - logvar.exp(), dim=1))
    return recon + beta * kl / pixels, recon, kl


def save_checkpoint(path: Path, model: DepthVAE, meta: dict) -> None:
    """Write state_dict (float16, half the bytes) + config + metadata; loadable with weights_only=True."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous().to(torch.float16 if v.is_floating_point() else v.dtype)
             for k, v in model.state_dict().items()}
    torch.save({"format": CHECKPOINT_FORMAT, "config": model.config(), "state_dict": state, "meta": meta}, path)


def load_vae(path: Path | str | None = None, device: str = "cpu") -> tuple[DepthVAE, dict]:
    """Load a checkpoint written by `save_checkpoint` (default: the shipped 64 x 112 VAE) in eval mode."""
    path = Path(path) if path is not None else default_vae_path()
    if not path.is_file():
        raise FileNotFoundError(f"no VAE checkpoint at {path}; train one with `mac vae train` or pass a path")
    ckpt = torch.load(path, map_location=device, weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint (format: {got!r})")
    model = DepthVAE(**ckpt["config"]).to(device)
    model.load_state_dict(ckpt["state_dict"])  # copies cast the stored float16 to float32
    model.eval()
    return model, dict(ckpt.get("meta", {}))


class DepthEncoder:
    """Frozen encoder: depth (n, 1, H, W) or (1, H, W) float32 in [0, 1] -> posterior mean (n, latent_dim)."""

    def __init__(self, model: DepthVAE, device: str = "cpu", meta: dict | None = None):
        # channels-last convolutions: the same latents (to float rounding), 13-26 % less CPU an image on one
        # thread at the batches actors encode (1-8 images; README, "the last 10 %")
        model = model.to(device).eval().to(memory_format=torch.channels_last)
        for p in model.parameters():
            p.requires_grad_(False)
        self._model = model
        self.device = torch.device(device)
        self.depth_shape: tuple[int, int] = model.depth_shape
        self.latent_dim: int = model.latent_dim
        self.meta = dict(meta or {})

    @classmethod
    def load(cls, path: Path | str | None = None, device: str = "cpu") -> DepthEncoder:
        """Load a checkpoint (default: `default_vae_path()`, the shipped 64 x 112 VAE)."""
        model, meta = load_vae(path, device)
        log.debug("loaded depth encoder %s (%s, latent %d)", path or default_vae_path(), model.depth_shape,
                  model.latent_dim)
        return cls(model, device, meta)

    def encode(self, depth: np.ndarray) -> np.ndarray:
        """Mean latent (n, latent_dim) float32; deterministic, no sampling."""
        x = self._check(depth)
        with torch.inference_mode():
            t = torch.from_numpy(x).to(self.device).contiguous(memory_format=torch.channels_last)
            mean, _ = self._model.encode_stats(t)
            return mean.cpu().numpy()

    def policy_obs(self, observations) -> np.ndarray:
        """The policy's input for env observations (dicts with `depth` and `xi`): (n, latent_dim + 1)
        float32 rows [mean latent, xi], the layout actors, the learner and baselines all share.
        Observations that carry `proprio` (the env's `proprio=True`) append it: [latent, xi, proprio]."""
        depth = np.stack([o["depth"] for o in observations])
        parts = [self.encode(depth), np.stack([o["xi"] for o in observations]).astype(np.float32)]
        if "proprio" in observations[0]:
            parts.append(np.stack([o["proprio"] for o in observations]).astype(np.float32))
        return np.concatenate(parts, axis=1)

    def _check(self, depth) -> np.ndarray:
        h, w = self.depth_shape
        if not isinstance(depth, np.ndarray):
            raise ValueError(f"expected a numpy array of shape (n, 1, {h}, {w}) float32, got {type(depth).__name__}")
        if depth.dtype != np.float32:
            raise ValueError(f"expected depth dtype float32, got {depth.dtype}; use depth.astype(np.float32)")
        got = tuple(depth.shape)
        if depth.ndim == 3:
            depth = depth[None]
        if depth.ndim != 4 or depth.shape[1:] != (1, h, w) or depth.shape[0] == 0:
            raise ValueError(
                f"expected depth of shape (n, 1, {h}, {w}) or (1, {h}, {w}), got {got}; "
                f"this encoder was trained at {h}x{w}: make the env with depth_shape=({h}, {w}) or load another VAE"
            )
        return np.ascontiguousarray(depth)
