"""Tokenizers: raw windows <-> patch sequences, and static-shape random masking.

Optical windows [B, T, H, W, 3] become tubelets of patch_time x p x p pixels ordered (t, row,
col); taxel windows [B, T, C] become temporal patches of patch_time frames (or, with the spec's
taxel_tokens="taxel", patch_time frames of one taxel's 3 axes, ordered (t, taxel)). All are exact
reshapes, so `unpatchify(patchify(x)) == x` bit for bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from htt_jax.sensors import SensorSpec


def patchify(spec: SensorSpec, x):
  """[B, T, H, W, 3] or [B, T, C] -> patches [B, N, patch_dim]."""
  pt = spec.patch_time
  if spec.is_optical:
    b, t, h, w, c = x.shape
    p = spec.patch_size
    x = x.reshape(b, t // pt, pt, h // p, p, w // p, p, c)
    x = x.transpose(0, 1, 3, 5, 2, 4, 6, 7)  # B, t', row, col, pt, p, p, c
    return x.reshape(b, (t // pt) * (h // p) * (w // p), pt * p * p * c)
  b, t, c = x.shape
  if spec.taxel_tokens == "taxel":
    x = x.reshape(b, t // pt, pt, c // 3, 3).transpose(0, 1, 3, 2, 4)  # B, t', taxel, pt, axis
    return x.reshape(b, (t // pt) * (c // 3), pt * 3)
  return x.reshape(b, t // pt, pt * c)


def unpatchify(spec: SensorSpec, patches, frames_shape):
  """Inverse of `patchify`; `frames_shape` is the window shape without the batch axis."""
  pt = spec.patch_time
  b = patches.shape[0]
  if spec.is_optical:
    t, h, w, c = frames_shape
    p = spec.patch_size
    x = patches.reshape(b, t // pt, h // p, w // p, pt, p, p, c)
    x = x.transpose(0, 1, 4, 2, 5, 3, 6, 7)
    return x.reshape(b, t, h, w, c)
  t, c = frames_shape
  if spec.taxel_tokens == "taxel":
    x = patches.reshape(b, t // pt, c // 3, pt, 3).transpose(0, 1, 3, 2, 4)
    return x.reshape(b, t, c)
  return patches.reshape(b, t, c)


def token_grid(spec: SensorSpec, image_size: int | None) -> tuple[int, ...]:
  """Token grid shape: (time, rows, cols) for optical, (time,) for taxel, and with
  taxel_tokens="taxel" (time, *taxel_grid) or (time, taxels)."""
  time_tokens = spec.frames_per_window // spec.patch_time
  if spec.is_optical:
    side = image_size // spec.patch_size
    return (time_tokens, side, side)
  if spec.taxel_tokens == "taxel":
    return (time_tokens,) + (tuple(spec.taxel_grid) or (spec.taxels,))
  return (time_tokens,)


def num_masked(num_tokens: int, ratio: float) -> int:
  """round(ratio * N), kept inside [1, N - 1] so both index sets are non-empty."""
  return min(max(int(round(ratio * num_tokens)), 1), num_tokens - 1)


def random_masking(rng, batch: int, num_tokens: int, ratio: float):
  """Per-sample random split of token ids into kept and masked sets of static size.

  Returns:
    keep_ids_BxK, mask_ids_BxM: int32 token indices; K + M = num_tokens, M = round(ratio * N).
  """
  m = num_masked(num_tokens, ratio)
  ids_BxN = jnp.argsort(jax.random.uniform(rng, (batch, num_tokens)), axis=1).astype(jnp.int32)
  return ids_BxN[:, : num_tokens - m], ids_BxN[:, num_tokens - m:]


def tube_masking(rng, batch: int, time_tokens: int, num_tokens: int, ratio: float):
  """Random masking of token *positions*, the same at every time step (VideoMAE's tube masking):
  a masked patch is then never visible at a neighbouring time, where it could be copied from.

  Token ids are time-major (`patchify`: id = t * S + s, S = num_tokens // time_tokens). Returns
  keep_ids_BxK, mask_ids_BxM like `random_masking`, with M = time_tokens * round(ratio * S).
  """
  s = num_tokens // time_tokens
  keep_s, mask_s = random_masking(rng, batch, s, ratio)
  offsets = (jnp.arange(time_tokens, dtype=jnp.int32) * s)[None, :, None]
  return ((offsets + keep_s[:, None, :]).reshape(batch, -1),
          (offsets + mask_s[:, None, :]).reshape(batch, -1))


def drop_taxels(rng, spec: SensorSpec, patches_BxKxP, ratio: float):
  """Blanks (sets to 0, the store's per-channel mean) round(ratio * taxels) taxels of each
  sample, all of their axes, in every one of its temporal patches [B, K, patch_time * C].

  Taxel channels come as (x, y, z) triples, channel = 3 * taxel + axis (every registry taxel
  layout); a sensor whose channel count is not a multiple of 3 is treated as one axis per taxel.
  """
  if spec.taxel_tokens != "time":
    raise ValueError(f"sensor {spec.name!r}: drop_taxels blanks taxels inside temporal patches; with "
                     f"taxel_tokens={spec.taxel_tokens!r} mask taxel tokens instead")
  c = spec.channels
  axes = 3 if c % 3 == 0 else 1
  taxels = c // axes
  n_drop = min(max(int(round(ratio * taxels)), 1), taxels - 1)
  b, k, _ = patches_BxKxP.shape
  u = jax.random.uniform(rng, (b, taxels))
  keep_BxC = jnp.repeat(u > jnp.sort(u, axis=1)[:, n_drop - 1:n_drop], axes, axis=1)
  x = patches_BxKxP.reshape(b, k, spec.patch_time, c)
  return jnp.where(keep_BxC[:, None, None, :], x, 0).reshape(b, k, -1)


def gather_tokens(x_BxNxD, ids_BxK):
  """x[b, ids[b]] for every sample: [B, N, D], [B, K] -> [B, K, D]."""
  return jnp.take_along_axis(x_BxNxD, ids_BxK[..., None], axis=1)


def id_mask(ids_BxK, num_tokens: int):
  """[B, K] token ids -> [B, num_tokens] float32, 1 at the tokens named and 0 elsewhere."""
  rows = jnp.arange(ids_BxK.shape[0])[:, None]
  return jnp.zeros((ids_BxK.shape[0], num_tokens), jnp.float32).at[rows, ids_BxK].set(1.0)
