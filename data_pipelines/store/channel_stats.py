"""Per-channel mean and variance accumulated over many frames, mergeable across shards.

Stored as (count, mean, m2) with m2 = sum of squared deviations from the mean, merged with
Chan et al.'s pairwise formula: this stays accurate in float64 where sum / sum-of-squares
would cancel catastrophically for large counts.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# A channel whose std is below this is constant in the data; it is left unscaled (std = 1)
# instead of being blown up by a division by ~0.
MIN_STD = 1e-6


@dataclasses.dataclass
class ChannelStats:
  """count: values per channel; mean, m2: float64 [C]."""

  count: int
  mean: np.ndarray
  m2: np.ndarray

  @classmethod
  def empty(cls, channels: int) -> "ChannelStats":
    return cls(0, np.zeros(channels), np.zeros(channels))

  @classmethod
  def of(cls, values: np.ndarray) -> "ChannelStats":
    """Stats of `values` [..., C] (any leading shape)."""
    flat = np.asarray(values, np.float64).reshape(-1, values.shape[-1])
    mean = flat.mean(axis=0) if len(flat) else np.zeros(flat.shape[1])
    return cls(len(flat), mean, ((flat - mean) ** 2).sum(axis=0))

  def merge(self, other: "ChannelStats") -> "ChannelStats":
    if other.count == 0:
      return self
    if self.count == 0:
      return other
    n = self.count + other.count
    delta = other.mean - self.mean
    mean = self.mean + delta * (other.count / n)
    m2 = self.m2 + other.m2 + delta ** 2 * (self.count * other.count / n)
    return ChannelStats(n, mean, m2)

  def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) as float32 [C]; population std, constant channels get std 1."""
    std = np.sqrt(self.m2 / max(self.count, 1))
    std = np.where(std < MIN_STD, 1.0, std)
    return self.mean.astype(np.float32), std.astype(np.float32)

  def to_json(self) -> dict:
    return {"count": int(self.count), "mean": self.mean.tolist(), "m2": self.m2.tolist()}

  @classmethod
  def from_json(cls, d: dict) -> "ChannelStats":
    return cls(int(d["count"]), np.asarray(d["mean"], np.float64), np.asarray(d["m2"], np.float64))
