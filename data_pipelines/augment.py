"""Label-preserving symmetries of tactile windows: the square's 8 turns and mirrors.

An optical gel image is turned or mirrored; a square taxel grid is turned or mirrored with each
taxel's (x, y) vector turned with it. Physically only roughly: the gel's lights, a 4:3 frame's
resized pixel aspect and each taxel's gain do not turn with it.

  turn / dihedral / taxel_dihedral   per window or per batch (the probes' finetuning, k at random);
  PairedDihedral                     a pretraining `pipeline.Augment`: one symmetry per paired
                                     sample, the same for every sensor of the pair.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from data_pipelines.sim import taxel as sim_taxel

# Square taxel grids with the registry's channel layout: the simulator's models of them.
TAXEL_GRIDS = {m.name: m.rows for m in sim_taxel.MODELS.values() if m.rows == m.cols}

# What symmetry k does to a vector (x along W, y along H): a quarter turn takes (x, y) to
# (y, -x); the mirror negates x.
_QUARTER, _MIRROR = np.array([[0.0, 1.0], [-1.0, 0.0]]), np.diag([-1.0, 1.0])
VECTOR_MAPS = np.stack([(_MIRROR if k >= 4 else np.eye(2)) @ np.linalg.matrix_power(_QUARTER, k % 4)
                        for k in range(8)]).astype(np.float32)


def turn(w: np.ndarray, k: int) -> np.ndarray:
  """One window [T, H, W, ...] under symmetry k of the square: k % 4 quarter turns of (H, W)
  (np.rot90 moves (row, col) to (W-1-col, row)), then W mirrored for k >= 4."""
  w = np.rot90(w, k % 4, axes=(1, 2))
  return w[:, :, ::-1] if k >= 4 else w


def turn_taxels(w: np.ndarray, k: int, grid: int, norm_stats) -> np.ndarray:
  """One normalised taxel window [T, 3 * grid**2] (channel = 3 * (grid * row + col) + axis, x
  along columns, y along rows) under symmetry k: the grid turned as `turn` turns an image, each
  taxel's (x, y) turned with it. The symmetry acts on the signal (x * std + mean, normalisation
  undone), then it is normalised again."""
  mean, std = (np.asarray(a, np.float32) for a in norm_stats)
  t = w.shape[0]
  v = turn((w * std + mean).reshape(t, grid, grid, 3), k).copy()
  v[..., :2] = v[..., :2] @ VECTOR_MAPS[k].T
  return ((v.reshape(t, -1) - mean) / std).astype(np.float32)


def dihedral(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
  """Optical windows [B, T, H, W, C] (H == W), each under a random one of the 8 symmetries."""
  return np.stack([turn(w, k) for w, k in zip(x, rng.integers(8, size=len(x)))])


def taxel_dihedral(x: np.ndarray, grid: int, norm_stats, rng: np.random.Generator) -> np.ndarray:
  """Normalised taxel windows [B, T, 3 * grid**2], each under a random one of the 8 symmetries
  (`turn_taxels`)."""
  return np.stack([turn_taxels(w, k, grid, norm_stats) for w, k in zip(x, rng.integers(8, size=len(x)))])


class PairedDihedral:
  """`pipeline.Augment` for pretraining: each paired sample under one random symmetry, the same
  for both sensors, so a pair's contact turns as one. Every sensor of `specs` must be optical
  (square input) or a square taxel grid (`TAXEL_GRIDS`); a sample's other sensors pass as
  they are.

  norm_stats: {sensor: (mean, std)} the taxel windows are normalised with (the store's).
  """

  def __init__(self, specs: Mapping[str, object], norm_stats: Mapping[str, tuple]):
    unknown = [s for s, spec in specs.items() if not spec.is_optical and s not in TAXEL_GRIDS]
    if unknown:
      raise ValueError(f"dihedral augmentation: taxel sensor(s) {unknown} have no square grid "
                       f"(square grids: {sorted(TAXEL_GRIDS)})")
    self.specs = dict(specs)
    self.norm_stats = {s: norm_stats[s] for s, spec in self.specs.items() if not spec.is_optical}

  def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
    k = int(rng.integers(8))
    return {s: self._turn(s, w, k) if s in self.specs else w for s, w in sample.items()}

  def _turn(self, sensor: str, w: np.ndarray, k: int) -> np.ndarray:
    if self.specs[sensor].is_optical:
      return np.ascontiguousarray(turn(w, k))
    return turn_taxels(w, k, TAXEL_GRIDS[sensor], self.norm_stats[sensor])
