"""Losses, all in float32: norm-pix MAE reconstruction and latent alignment (paper eqs. 1-2)."""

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


def align_loss(pred_BxMxD, target_BxMxD):
  """MSE between predicted and (stop-gradient) target trunk tokens at masked positions."""
  diff = pred_BxMxD.astype(jnp.float32) - target_BxMxD.astype(jnp.float32)
  return jnp.mean(diff * diff)
