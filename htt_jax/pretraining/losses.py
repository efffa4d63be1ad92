"""Losses, all in float32: norm-pix MAE reconstruction and latent alignment (paper eqs. 1-2),
and a phase-blind spectral reconstruction term for optical patches (not in the paper)."""

from __future__ import annotations

import jax.numpy as jnp


def norm_pix(patches_BxMxP, eps: float = 1e-6):
  """Per-patch standardised target (MAE's norm_pix_loss)."""
  patches = patches_BxMxP.astype(jnp.float32)
  mean = patches.mean(axis=-1, keepdims=True)
  var = patches.var(axis=-1, keepdims=True)
  return (patches - mean) / jnp.sqrt(var + eps)


def mae_loss(pred_BxMxP, target_patches_BxMxP, *, norm_pix_target: bool = True):
  """MSE on the masked patches against their norm-pix target (paper eq. 1), or against the
  patches as they are (already normalised per channel with the store's statistics), which keeps
  each patch's level and scale: for a taxel patch, the load."""
  target = target_patches_BxMxP.astype(jnp.float32)
  if norm_pix_target:
    target = norm_pix(target)
  diff = pred_BxMxP.astype(jnp.float32) - target
  return jnp.mean(diff * diff)


def log_amplitude_spectrum(patches_BxMxP, patch_time: int, patch_size: int):
  """log(1 + |rfft2|) of every tubelet frame and colour channel of optical patches
  [B, M, patch_time * p * p * 3] -> [B, M, patch_time, p, p // 2 + 1, 3]: what a patch's texture
  is (its scale and orientation) without where it is (the phase)."""
  b, m, _ = patches_BxMxP.shape
  x = patches_BxMxP.astype(jnp.float32).reshape(b, m, patch_time, patch_size, patch_size, -1)
  f = jnp.fft.rfft2(x, axes=(-3, -2))
  return jnp.log1p(jnp.sqrt(jnp.real(f) ** 2 + jnp.imag(f) ** 2 + 1e-6))


def spectral_loss(pred_BxMxP, target_patches_BxMxP, patch_time: int, patch_size: int):
  """MSE between the log amplitude spectra of predicted and target optical patches (after
  MaskFeat's and masked frequency modelling's phase-robust targets). A masked patch's texture
  phase cannot be predicted from the visible ones, so the pixel MSE is best served by a blur;
  its amplitude spectrum can, and predicting it asks the encoder for the texture's scale."""
  diff = (log_amplitude_spectrum(pred_BxMxP, patch_time, patch_size)
          - log_amplitude_spectrum(target_patches_BxMxP, patch_time, patch_size))
  return jnp.mean(diff * diff)


def summary_target(patches_BxNxP, spec):
  """The levels of a whole window from its patches [B, N, P]: an optical window's mean per token
  [B, N] (where the gel is pressed, and how deep), a taxel window's mean per channel [B, C] (the
  load on each taxel axis)."""
  patches = patches_BxNxP.astype(jnp.float32)
  if spec.is_optical:
    return patches.mean(axis=-1)
  return patches.reshape(patches.shape[0], -1, spec.channels).mean(axis=1)


def texture_target(patches_BxKxP, spec) -> list:
  """What the raw-signal baselines read the object from, without where, of the patches [B, K, P]
  given, as a list of parts: optical, the mean over patches of each one's log amplitude spectrum
  [B, pt * p * (p//2+1) * 3] (the texture's scale and orientation); taxel, the channel means
  sorted within each axis (the load's distribution over taxels) and each channel's standard
  deviation over time (vibration), [B, C] each."""
  patches = patches_BxKxP.astype(jnp.float32)
  b = patches.shape[0]
  if spec.is_optical:
    return [log_amplitude_spectrum(patches, spec.patch_time, spec.patch_size).mean(axis=1).reshape(b, -1)]
  series = patches.reshape(b, -1, spec.channels)             # [B, time, C]
  axes = 3 if spec.channels % 3 == 0 else 1                   # (x, y, z) per taxel, or one axis
  by_axis = jnp.sort(series.mean(axis=1).reshape(b, -1, axes), axis=1)  # [B, taxels, axes], taxels sorted
  return [by_axis.reshape(b, -1), series.std(axis=1)]


def summary_loss(pred_BxS, parts) -> jnp.ndarray:
  """Sum over parts of the MSE between the head's slice for that part and the part."""
  total, start = 0.0, 0
  for part in parts:
    diff = pred_BxS[:, start:start + part.shape[1]].astype(jnp.float32) - part
    total += jnp.mean(diff * diff)
    start += part.shape[1]
  return total


def align_loss(pred_BxMxD, target_BxMxD):
  """MSE between predicted and (stop-gradient) target trunk tokens at masked positions."""
  diff = pred_BxMxD.astype(jnp.float32) - target_BxMxD.astype(jnp.float32)
  return jnp.mean(diff * diff)
