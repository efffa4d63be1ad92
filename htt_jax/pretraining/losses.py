"""Losses, all in float32: norm-pix MAE reconstruction and latent alignment (paper eqs. 1-2)."""

from __future__ import annotations

import jax.numpy as jnp


def norm_pix(patches_BxMxP, eps: float = 1e-6):
  """Per-patch standardised target (MAE's norm_pix_loss)."""
  patches = patches_BxMxP.astype(jnp.float32)
  mean = patches.mean(axis=-1, keepdims=True)
  var = patches.var(axis=-1, keepdims=True)
  return (patches - mean) / jnp.sqrt(var + eps)


def mae_loss(pred_BxMxP, target_patches_BxMxP):
  """MSE on the masked patches against their norm-pix target."""
  diff = pred_BxMxP.astype(jnp.float32) - norm_pix(target_patches_BxMxP)
  return jnp.mean(diff * diff)


def align_loss(pred_BxMxD, target_BxMxD):
  """MSE between predicted and (stop-gradient) target trunk tokens at masked positions."""
  diff = pred_BxMxD.astype(jnp.float32) - target_BxMxD.astype(jnp.float32)
  return jnp.mean(diff * diff)
