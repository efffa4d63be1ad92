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


def summary_target(patches_BxNxP, is_optical: bool, channels: int):
  """The levels of a whole window from its patches [B, N, P]: an optical window's mean per token
  [B, N] (where the gel is pressed, and how deep), a taxel window's mean per channel [B, C] (the
  load on each taxel axis)."""
  patches = patches_BxNxP.astype(jnp.float32)
  if is_optical:
    return patches.mean(axis=-1)
  b = patches.shape[0]
  return patches.reshape(b, -1, channels).mean(axis=1)


def align_loss(pred_BxMxD, target_BxMxD):
  """MSE between predicted and (stop-gradient) target trunk tokens at masked positions."""
  diff = pred_BxMxD.astype(jnp.float32) - target_BxMxD.astype(jnp.float32)
  return jnp.mean(diff * diff)
