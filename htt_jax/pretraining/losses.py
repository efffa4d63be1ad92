"""Losses, all in float32: norm-pix MAE reconstruction and latent alignment (paper eqs. 1-2),
and a phase-blind spectral reconstruction term for optical patches (not in the paper)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from htt_jax.model.summaries import log_amplitude_spectrum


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


def spectral_loss(pred_BxMxP, target_patches_BxMxP, patch_time: int, patch_size: int):
  """MSE between the log amplitude spectra of predicted and target optical patches (after
  MaskFeat's and masked frequency modelling's phase-robust targets). A masked patch's texture
  phase cannot be predicted from the visible ones, so the pixel MSE is best served by a blur;
  its amplitude spectrum can, and predicting it asks the encoder for the texture's scale."""
  diff = (log_amplitude_spectrum(pred_BxMxP, patch_time, patch_size)
          - log_amplitude_spectrum(target_patches_BxMxP, patch_time, patch_size))
  return jnp.mean(diff * diff)


def summary_loss(pred_BxS, parts, *, standardise: bool = False) -> jnp.ndarray:
  """Sum over parts of the MSE between the head's slice for that part and the part. standardise:
  each value's squared error divided by its variance over the batch (floored at 1 % of the
  part's mean variance), so the loss is the fraction of each value's variance the head leaves
  unexplained, and a part's small-variance values count as much as its large ones (as they do
  for a linear probe, which standardises its features)."""
  total, start = 0.0, 0
  for part in parts:
    diff = pred_BxS[:, start:start + part.shape[1]].astype(jnp.float32) - part
    err = diff * diff
    if standardise:
      var = jax.lax.stop_gradient(part.var(axis=0))
      err = err / (var + 0.01 * var.mean() + 1e-8)
    total += jnp.mean(err)
    start += part.shape[1]
  return total


def token_l2(tokens_BxKxD):
  """Mean over tokens and channels of the squared token values: a random-init encoder's output
  sits near 3.5 per channel on the CPU default's taxel windows, a pretrained one's near 18 (E31)."""
  x = tokens_BxKxD.astype(jnp.float32)
  return jnp.mean(x * x)


def align_loss(pred_BxMxD, target_BxMxD):
  """MSE between predicted and (stop-gradient) target trunk tokens at masked positions."""
  diff = pred_BxMxD.astype(jnp.float32) - target_BxMxD.astype(jnp.float32)
  return jnp.mean(diff * diff)
