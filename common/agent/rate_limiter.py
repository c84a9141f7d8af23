"""Pure sample-to-insert ratio limiter, after DeepMind Reverb's ``SampleToInsertRatio``. No I/O.

With ``diff = inserts * samples_per_insert - samples`` and ``offset = samples_per_insert *
min_size_to_sample``, sampling is allowed while ``diff`` stays >= ``offset - error_buffer`` and
inserting while it stays <= ``offset + error_buffer``; inserts are always free until
``min_size_to_sample`` items exist. The server asks before acting and reports after::

    if limiter.can_sample(64):
        batch = buffer.sample(64, rng)
        limiter.on_sample(64)

Batches make the check coarse: with inserts of ``k`` items and samples of ``m``, the window must be
wider than one step of each or neither side can move; see :meth:`RateLimiter.required_error_buffer`.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

from common.config import required_error_buffer

_SETTINGS = ("samples_per_insert", "min_size_to_sample", "error_buffer")


def _is_number(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


class RateLimiter:
    """Keeps ``samples / inserts`` near ``samples_per_insert`` within ``error_buffer`` items."""

    def __init__(self, samples_per_insert: float, min_size_to_sample: int, error_buffer: float):
        if not _is_number(samples_per_insert) or samples_per_insert <= 0:
            raise ValueError(f"samples_per_insert: expected a finite number > 0, got {samples_per_insert!r}")
        if not isinstance(min_size_to_sample, numbers.Integral) or isinstance(min_size_to_sample, bool) or (
            min_size_to_sample < 1
        ):
            raise ValueError(f"min_size_to_sample: expected an int >= 1, got {min_size_to_sample!r}")
        floor = max(1.0, float(samples_per_insert))
        if not _is_number(error_buffer) or error_buffer < floor:
            # Reverb's rule: a narrower window can block single inserts or samples for good.
            raise ValueError(
                f"error_buffer: expected a finite number >= max(1, samples_per_insert) = {floor}, "
                f"got {error_buffer!r}"
            )
        self.samples_per_insert = float(samples_per_insert)
        self.min_size_to_sample = int(min_size_to_sample)
        self.error_buffer = float(error_buffer)
        offset = self.samples_per_insert * self.min_size_to_sample
        self.min_diff = offset - self.error_buffer
        self.max_diff = offset + self.error_buffer
        self.inserts = 0
        self.samples = 0

    @staticmethod
    def required_error_buffer(samples_per_insert: float, insert_batch: int, sample_batch: int) -> float:
        """Smallest error_buffer under which batched inserts of ``insert_batch`` and samples of
        ``sample_batch`` items can never both be refused."""
        return required_error_buffer(samples_per_insert, insert_batch, sample_batch)

    @property
    def diff(self) -> float:
        return self.inserts * self.samples_per_insert - self.samples

    def can_sample(self, n: int = 1) -> bool:
        """True when ``min_size_to_sample`` items exist and ``n`` more samples keep diff >= min_diff."""
        if n < 1:
            raise ValueError(f"n: expected >= 1, got {n}")
        if self.inserts < self.min_size_to_sample:
            return False
        return self.inserts * self.samples_per_insert - self.samples - n >= self.min_diff

    def can_insert(self, n: int = 1) -> bool:
        """True while inserting ``n`` more keeps diff <= max_diff (always, below the minimum size)."""
        if n < 1:
            raise ValueError(f"n: expected >= 1, got {n}")
        if self.inserts + n <= self.min_size_to_sample:
            return True
        return (self.inserts + n) * self.samples_per_insert - self.samples <= self.max_diff

    def assume_allowance_used(self) -> None:
        """After a crash the samples drawn since the last snapshot are unknown: count them as every
        sample the ratio allowed, so a restarted replay never lets the learner run ahead."""
        if self.inserts >= self.min_size_to_sample:
            self.samples = max(self.samples, math.floor(self.inserts * self.samples_per_insert - self.min_diff))

    def on_insert(self, n: int) -> None:
        if n < 0:
            raise ValueError(f"n: expected >= 0, got {n}")
        self.inserts += n

    def on_sample(self, n: int) -> None:
        if n < 0:
            raise ValueError(f"n: expected >= 0, got {n}")
        self.samples += n

    def state(self) -> dict[str, Any]:
        """Settings and counters, to be saved with the buffer snapshot they describe."""
        return {
            "samples_per_insert": self.samples_per_insert,
            "min_size_to_sample": self.min_size_to_sample,
            "error_buffer": self.error_buffer,
            "inserts": self.inserts,
            "samples": self.samples,
        }

    @classmethod
    def from_state(cls, state: dict[str, Any], **settings: Any) -> RateLimiter:
        """Restore counters from :meth:`state`; ``settings`` (constructor keywords) override the saved ones.

        When the settings change, the sample counter is moved so that ``diff`` lies inside the new
        window: stale counters from another ratio must not block inserts or samples for good
        (Reverb issue #103).
        """
        missing = [k for k in (*_SETTINGS, "inserts", "samples") if k not in state]
        if missing:
            raise ValueError(f"rate limiter state: missing {missing}; was it written by RateLimiter.state()?")
        unknown = set(settings) - set(_SETTINGS)
        if unknown:
            raise ValueError(f"rate limiter settings: unknown {sorted(unknown)}")
        saved = {  # np.load hands back numpy scalars; settle on Python numbers
            "samples_per_insert": float(state["samples_per_insert"]),
            "min_size_to_sample": int(state["min_size_to_sample"]),
            "error_buffer": float(state["error_buffer"]),
        }
        lim = cls(**{**saved, **settings})
        inserts, samples = int(state["inserts"]), int(state["samples"])
        if inserts < 0 or samples < 0:
            raise ValueError(f"rate limiter state: counters must be >= 0, got {inserts=} {samples=}")
        lim.inserts, lim.samples = inserts, samples
        changed = any(settings.get(k, saved[k]) != saved[k] for k in saved)
        if changed and inserts >= lim.min_size_to_sample:
            if lim.diff > lim.max_diff:
                lim.samples += math.ceil(lim.diff - lim.max_diff)
            elif lim.diff < lim.min_diff:
                lim.samples = max(0, lim.samples - math.ceil(lim.min_diff - lim.diff))
        return lim
