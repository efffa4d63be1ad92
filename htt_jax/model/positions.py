"""Fixed sin-cos position embeddings: 2-D space + time for tubelets, 1-D time for taxels."""

from __future__ import annotations

import numpy as np

from htt_jax.model import tokenizers


def sincos_1d(dim: int, positions: np.ndarray) -> np.ndarray:
  """[L] positions -> [L, dim] (half sin, half cos; MAE's `get_1d_sincos_pos_embed`)."""
  if dim % 2:
    raise ValueError(f"sin-cos embedding needs an even width, got {dim}")
  omega = 1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
  angles = np.asarray(positions, np.float64).reshape(-1)[:, None] * omega[None]
  return np.concatenate([np.sin(angles), np.cos(angles)], axis=1)


def sincos_grid(dim: int, grid: tuple[int, ...]) -> np.ndarray:
  """Embedding for a token grid ((time,) or (time, rows, cols)), flattened row-major: [N, dim].

  The width is split evenly between the grid axes (each part even), the remainder goes to time.
  """
  axes = len(grid)
  part = (dim // axes) // 2 * 2
  widths = [dim - part * (axes - 1)] + [part] * (axes - 1)
  coords = np.meshgrid(*[np.arange(n) for n in grid], indexing="ij")
  emb = [sincos_1d(w, c.reshape(-1)) for w, c in zip(widths, coords)]
  return np.concatenate(emb, axis=1).astype(np.float32)


def for_sensor(spec, image_size: int | None, dim: int) -> np.ndarray:
  """[N, dim] embedding of every token position of one sensor's window."""
  return sincos_grid(dim, tokenizers.token_grid(spec, image_size))
