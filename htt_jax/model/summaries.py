"""What the summary heads (`ModelConfig.summary_heads`, not in the paper) predict of a window,
from its patches: its levels and, optionally, its texture statistics and image power (float32,
pure jnp).

  levels                  where and how hard the window is pressed
  texture                 what the raw-signal baselines read the object from, without where
  image_power             an optical window's radial power spectrum, scales beyond a patch included
  load_shape              a taxel window's load spread over its taxels, without its level or scale
  log_amplitude_spectrum  an optical patch's texture (also the spectral MAE loss's target)
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from htt_jax.model import tokenizers


def log_amplitude_spectrum(patches_BxMxP, patch_time: int, patch_size: int):
  """log(1 + |rfft2|) of every tubelet frame and colour channel of optical patches
  [B, M, patch_time * p * p * 3] -> [B, M, patch_time, p, p // 2 + 1, 3]: what a patch's texture
  is (its scale and orientation) without where it is (the phase)."""
  b, m, _ = patches_BxMxP.shape
  x = patches_BxMxP.astype(jnp.float32).reshape(b, m, patch_time, patch_size, patch_size, -1)
  f = jnp.fft.rfft2(x, axes=(-3, -2))
  return jnp.log1p(jnp.sqrt(jnp.real(f) ** 2 + jnp.imag(f) ** 2 + 1e-6))


def levels(patches_BxNxP, spec):
  """The levels of a whole window from its patches [B, N, P]: an optical window's mean per token
  [B, N] (where the gel is pressed, and how deep), a taxel window's mean per channel [B, C] (the
  load on each taxel axis)."""
  patches = patches_BxNxP.astype(jnp.float32)
  if spec.is_optical:
    return patches.mean(axis=-1)
  b = patches.shape[0]
  if spec.taxel_tokens == "taxel":  # tokens (time, taxel) of patch_time x 3 values
    return patches.reshape(b, -1, spec.taxels, spec.patch_time, 3).mean(axis=(1, 3)).reshape(b, -1)
  return patches.reshape(b, -1, spec.channels).mean(axis=1)


def texture(patches_BxKxP, spec) -> list:
  """What the raw-signal baselines read the object from, without where, of the patches [B, K, P]
  given, as a list of parts: optical, the mean over patches of each one's log amplitude spectrum
  [B, pt * p * (p//2+1) * 3] (the texture's scale and orientation); taxel, the channel means
  sorted within each axis (the load's distribution over taxels) and each channel's standard
  deviation over time (vibration), [B, C] each (with taxel_tokens="taxel", of the K taxel
  patches given: [B, 3K] each, a taxel seen at two times counted twice)."""
  patches = patches_BxKxP.astype(jnp.float32)
  b = patches.shape[0]
  if spec.is_optical:
    return [log_amplitude_spectrum(patches, spec.patch_time, spec.patch_size).mean(axis=1).reshape(b, -1)]
  if spec.taxel_tokens == "taxel":  # each patch is one taxel's (x, y, z) over patch_time frames
    series = patches.reshape(b, -1, spec.patch_time, 3).transpose(0, 2, 1, 3).reshape(b, spec.patch_time, -1)
    axes = 3                                                  # [B, time, K * 3]: the taxels given
  else:
    series = patches.reshape(b, -1, spec.channels)           # [B, time, C]
    axes = 3 if spec.channels % 3 == 0 else 1                 # (x, y, z) per taxel, or one axis
  by_axis = jnp.sort(series.mean(axis=1).reshape(b, -1, axes), axis=1)  # [B, taxels, axes], taxels sorted
  return [by_axis.reshape(b, -1), series.std(axis=1)]


LOAD_SHAPE_FLOOR = 0.1  # in the model's normalised units (one = a channel's std over the store)


def load_shape(patches_BxKxP, spec):
  """The shape of the normal load's distribution over the taxels of the patches given, without
  its level or scale [B, taxels]: the normal axis's sorted channel means (`texture`), less their
  mean over taxels, over their std over taxels plus `LOAD_SHAPE_FLOOR` (so a window with no
  contact does not blow its noise up). What `raw_features`' load_fraction reads: how the load is
  spread, not how hard the grasp is (BUILD_NOTES, issue 18, E25)."""
  if spec.is_optical:
    raise ValueError(f"sensor {spec.name!r}: the load shape is of (x, y, z) taxels")
  return load_shape_of_sorted(texture(patches_BxKxP, spec)[0], spec)


def load_shape_of_sorted(sorted_levels_BxC, spec):
  """`load_shape` from `texture`'s first part (channel means sorted within each of 3 axes)."""
  if spec.channels % 3:
    raise ValueError(f"sensor {spec.name!r}: the load shape is of (x, y, z) taxels")
  normal = sorted_levels_BxC.reshape(sorted_levels_BxC.shape[0], -1, 3)[..., 2]  # [B, taxels], sorted
  centred = normal - normal.mean(axis=1, keepdims=True)
  return centred / (normal.std(axis=1, keepdims=True) + LOAD_SHAPE_FLOOR)


def _radial_bands(height: int, width: int, bands: int) -> np.ndarray:
  """[height * (width // 2 + 1), bands]: each rfft2 frequency's share of a radial band's mean
  (bands of equal width up to 0.5 cycles per pixel, as `raw_features.optical_features`')."""
  radius = np.hypot(np.fft.fftfreq(height)[:, None], np.fft.rfftfreq(width)[None, :]).reshape(-1)
  edges = np.linspace(0.0, 0.5, bands + 1)
  member = (radius[:, None] >= edges[None, :-1]) & (radius[:, None] < edges[None, 1:])
  return (member / member.sum(axis=0)).astype(np.float32)


def image_power(patches_BxNxP, spec, image_size: int, visible_BxN=None, bands: int = 16):
  """The radial log power spectrum of the grey image that an optical window's patches make
  [B, N, P] (all of them, or those with `visible` 1, the others left black), each tubelet's
  frames averaged, then averaged over tubelets -> [B, bands]: the contact's shape at every scale
  up to the whole image, without where it is (a patch's spectrum stops at its size)."""
  t, rows, cols = tokenizers.token_grid(spec, image_size)
  p = spec.patch_size
  b = patches_BxNxP.shape[0]
  x = patches_BxNxP.astype(jnp.float32)
  if visible_BxN is not None:
    x = x * visible_BxN.astype(jnp.float32)[..., None]
  grey = x.reshape(b, t, rows, cols, spec.patch_time, p, p, -1).mean(axis=(4, 7))  # [B, t, rows, cols, p, p]
  image = grey.transpose(0, 1, 2, 4, 3, 5).reshape(b, t, rows * p, cols * p)
  f = jnp.fft.rfft2(image)
  power = (jnp.real(f) ** 2 + jnp.imag(f) ** 2).reshape(b, t, -1) / (rows * p * cols * p)
  return jnp.log1p(power @ _radial_bands(rows * p, cols * p, bands)).mean(axis=1)
