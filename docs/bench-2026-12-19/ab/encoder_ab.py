"""ms an image of the frozen encoder, NCHW (before) against channels-last (now), in turns: median of 7 rounds.

    .venv/bin/python docs/bench-2026-12-19/ab/encoder_ab.py
"""

import statistics
import time

import numpy as np
import torch

from common.nets.vae import DepthEncoder


def main() -> None:
    torch.set_num_threads(1)
    new = DepthEncoder.load()
    old = DepthEncoder.load()
    old._model.to(memory_format=torch.contiguous_format)

    def nchw(x: np.ndarray) -> np.ndarray:  # the previous path: NCHW input, NCHW weights
        with torch.inference_mode():
            return old._model.encode_stats(torch.from_numpy(x))[0].numpy()

    depth = np.random.default_rng(0).random((64, 1, 64, 112), dtype=np.float32)

    def ms_an_image(fn, n: int, reps: int) -> float:
        x = depth[:n]
        for _ in range(3):
            fn(x)
        t0 = time.perf_counter()
        for _ in range(reps):
            fn(x)
        return (time.perf_counter() - t0) / (reps * n) * 1e3

    print("max |new - old| latent", np.abs(new.encode(depth[:8]) - nchw(depth[:8])).max())
    res: dict = {}
    for _ in range(7):
        for n in (1, 2, 4, 8, 64):
            res.setdefault(("old", n), []).append(ms_an_image(nchw, n, max(20, 300 // n)))
            res.setdefault(("new", n), []).append(ms_an_image(new.encode, n, max(20, 300 // n)))
    for n in (1, 2, 4, 8, 64):
        a, b = statistics.median(res[("old", n)]), statistics.median(res[("new", n)])
        print(f"batch {n}: NCHW {a:.3f}  channels-last {b:.3f} ms an image  ratio {b / a:.2f}")


if __name__ == "__main__":
    main()
