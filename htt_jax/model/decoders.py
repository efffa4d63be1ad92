"""MAE decoders D_i: re-insert mask tokens at the masked positions and predict raw patches."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from htt_jax.model import blocks, positions
from htt_jax.sensors import SensorSpec


class Decoder(nn.Module):
  """(z_BxKxD visible latents, keep_ids_BxK, mask_ids_BxM) -> predicted patches [B, M, P].

  The sequence is [visible..., mask tokens...] with each token's own position added; attention
  is permutation-equivariant, so no un-shuffling is needed.
  """

  spec: SensorSpec
  image_size: int | None
  dim: int
  depth: int
  num_heads: int
  mlp_ratio: float = 4.0
  dtype_mm: Any = jnp.float32

  @nn.compact
  def __call__(self, z_BxKxD, keep_ids_BxK, mask_ids_BxM):
    pos_NxD = jnp.asarray(positions.for_sensor(self.spec, self.image_size, self.dim))
    b, k, _ = z_BxKxD.shape
    m = mask_ids_BxM.shape[1]
    mask_token = self.param("mask_token", nn.initializers.normal(0.02), (self.dim,))
    x = blocks.dense(self.dim, self.dtype_mm, "embed")(z_BxKxD)
    x = jnp.concatenate([x, jnp.broadcast_to(mask_token, (b, m, self.dim)).astype(x.dtype)], axis=1)
    x = x + pos_NxD[jnp.concatenate([keep_ids_BxK, mask_ids_BxM], axis=1)]
    for i in range(self.depth):
      # The last block computes only the masked rows, the only ones the head and loss read.
      last = i == self.depth - 1
      x = blocks.Block(self.dim, self.num_heads, self.mlp_ratio, self.dtype_mm, name=f"block{i}")(
          x, query_start=k if last else 0)
    if not self.depth:
      x = x[:, k:]
    x = blocks.layer_norm("norm")(x)
    return blocks.dense(self.spec.patch_dim(), self.dtype_mm, "head")(x)
