"""Reverb's rate limiter: MinSize and SampleToInsertRatio in one rule.

Sampling needs size >= min_size. With a ratio, the cursor `inserts * spi - samples` must
stay inside [min_diff, max_diff] = spi * min_size -/+ error_buffer: a sample that would push
it below min_diff waits for inserts, an insert that would push it above max_diff waits for
samples. Inserts that keep the table at or below min_size never wait. The limiter holds no
lock: the table calls it under its own, so counters and buffer contents move together.
"""
from __future__ import annotations

from dataclasses import dataclass
import math


@dataclass
class RateLimiter:
    min_size: int = 1
    samples_per_insert: float | None = None  # None: MinSize only
    error_buffer: float | None = None
    inserts: int = 0
    samples: int = 0

    def __post_init__(self):
        if self.min_size < 1:
            raise ValueError(f"min_size must be >= 1 (nothing can be sampled from an empty table), got {self.min_size}")
        if self.samples_per_insert is None:
            return
        if not self.samples_per_insert > 0:
            raise ValueError(f"samples_per_insert must be > 0, got {self.samples_per_insert}")
        if self.error_buffer is None:
            raise ValueError("samples_per_insert needs an error_buffer (the cursor's allowed drift)")
        # Narrower than this and one insert followed by one sample can already leave both
        # sides blocked (Reverb enforces the same bound).
        if self.error_buffer < max(1.0, self.samples_per_insert):
            raise ValueError(
                f"error_buffer {self.error_buffer} must be >= max(1, samples_per_insert={self.samples_per_insert})"
            )

    @property
    def min_diff(self) -> float:
        if self.samples_per_insert is None:
            return -math.inf
        return self.samples_per_insert * self.min_size - self.error_buffer

    @property
    def max_diff(self) -> float:
        if self.samples_per_insert is None:
            return math.inf
        return self.samples_per_insert * self.min_size + self.error_buffer

    @property
    def cursor(self) -> float:
        return self.inserts * (self.samples_per_insert or 0.0) - self.samples

    def can_insert(self, n: int, size: int) -> bool:
        if size + n <= self.min_size or self.samples_per_insert is None:
            return True
        return (self.inserts + n) * self.samples_per_insert - self.samples <= self.max_diff

    def can_sample(self, n: int, size: int) -> bool:
        if size < self.min_size:
            return False
        if self.samples_per_insert is None:
            return True
        return self.inserts * self.samples_per_insert - self.samples - n >= self.min_diff

    def never_admits(self, op: str, n: int) -> str | None:
        """Why a request of n items could wait forever whatever others do, else None."""
        if self.samples_per_insert is None:
            return None
        band = self.max_diff - self.min_diff
        moves = n * self.samples_per_insert if op == "insert" else n
        if moves > band:
            return (f"{op} of {n} moves the rate limiter cursor by {moves:g}, more than its band "
                    f"2 * error_buffer = {band:g}; raise error_buffer or send smaller batches")
        return None

    def config(self) -> dict:
        return {"min_size": self.min_size, "samples_per_insert": self.samples_per_insert,
                "error_buffer": self.error_buffer}
