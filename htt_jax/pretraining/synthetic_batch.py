"""Structured synthetic windows (no dataset needed): for smoke runs, tests and step benchmarks.

Optical: a Gaussian contact blob that moves and deepens over the window, plus a fixed texture;
taxel: spatially smooth channel responses to the same blob. Learnable, unlike white noise.
"""

from __future__ import annotations

import numpy as np

from htt_jax.model.htt import HTT


def _blob_track(rng, b, t):
  centre = rng.uniform(0.25, 0.75, size=(b, 1, 2)) + np.linspace(0, 1, t)[None, :, None] * rng.normal(0, 0.1, (b, 1, 2))
  depth = rng.uniform(0.3, 1.0, size=(b, 1)) * np.linspace(0.6, 1.0, t)[None]
  width = rng.uniform(0.08, 0.2, size=(b, 1))
  return centre, depth, width


def synthetic_window(model: HTT, sensor: str, batch: int, seed: int = 0) -> np.ndarray:
  """[batch, *model.window_shape(sensor)] float32: smooth, structured, noise-light values."""
  rng = np.random.default_rng([seed, sum(map(ord, sensor))])
  spec = model.spec(sensor)
  t = spec.frames_per_window
  centre, depth, width = _blob_track(rng, batch, t)
  if spec.is_optical:
    s = model.config.image_size
    yy, xx = np.meshgrid(np.linspace(0, 1, s), np.linspace(0, 1, s), indexing="ij")
    d2 = (yy[None, None] - centre[..., 0, None, None]) ** 2 + (xx[None, None] - centre[..., 1, None, None]) ** 2
    blob = depth[..., None, None] * np.exp(-d2 / (2 * width[..., None, None] ** 2))
    colour = np.array([1.0, -0.5, 0.3])
    texture = 0.2 * np.sin(40 * yy + 25 * xx)[None, None, ..., None]
    x = blob[..., None] * colour + texture * (blob[..., None] > 0.1)
  else:
    side = int(round(np.sqrt(spec.channels // 3))) if spec.channels % 3 == 0 else int(np.sqrt(spec.channels))
    grid = np.stack(np.meshgrid(np.linspace(0, 1, side), np.linspace(0, 1, side), indexing="ij"), -1).reshape(-1, 2)
    d2 = ((grid[None, None] - centre[:, :, None]) ** 2).sum(-1)
    normal = depth[..., None] * np.exp(-d2 / (2 * width[..., None] ** 2))
    per_axis = spec.channels // len(grid)
    axes = [normal * w for w in (0.3, -0.2, 1.0)[:per_axis]]
    x = np.stack(axes, -1).reshape(batch, t, -1)
    x = np.pad(x, ((0, 0), (0, 0), (0, spec.channels - x.shape[-1])))
    x = x + 0.01 * rng.normal(size=x.shape)
  return x.astype(np.float32)


def synthetic_batch(model: HTT, batch_size: int, seed: int = 0) -> dict:
  """{pair_name: {sensor: window batch}} with batch_size // num_pairs samples per pair."""
  per_pair = batch_size // len(model.pairs)
  return {"+".join(p): {s: synthetic_window(model, s, per_pair, seed) for s in p} for p in model.pairs}
