"""Cross-sensor predictors P_ij: predict the target's masked trunk tokens from the source."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from htt_jax.model import blocks, positions
from htt_jax.sensors import SensorSpec


class Predictor(nn.Module):
  """(source_BxSxD, visible target z_BxKxD, keep_ids_BxK, mask_ids_BxM) -> [B, M, D].

  Queries are the target's visible tokens followed by learnable mask tokens, each with its
  target position; every block self-attends over the queries, cross-attends to the source
  tokens, then applies an MLP (DESIGN §3).
  """

  target: SensorSpec
  image_size: int | None
  dim: int
  depth: int
  num_heads: int
  mlp_ratio: float = 4.0
  dtype_mm: Any = jnp.float32

  @nn.compact
  def __call__(self, source_BxSxD, z_BxKxD, keep_ids_BxK, mask_ids_BxM):
    pos_NxD = jnp.asarray(positions.for_sensor(self.target, self.image_size, self.dim))
    b, k, _ = z_BxKxD.shape
    m = mask_ids_BxM.shape[1]
    mask_token = self.param("mask_token", nn.initializers.normal(0.02), (self.dim,))
    source = blocks.dense(self.dim, self.dtype_mm, "source_embed")(source_BxSxD)
    q = blocks.dense(self.dim, self.dtype_mm, "query_embed")(z_BxKxD)
    q = jnp.concatenate([q, jnp.broadcast_to(mask_token, (b, m, self.dim)).astype(q.dtype)], axis=1)
    q = q + pos_NxD[jnp.concatenate([keep_ids_BxK, mask_ids_BxM], axis=1)]
    for i in range(self.depth):
      # The last block computes only the masked queries, the only ones the head and loss read.
      last = i == self.depth - 1
      q = blocks.CrossBlock(self.dim, self.num_heads, self.mlp_ratio, self.dtype_mm,
                            name=f"block{i}")(q, source, query_start=k if last else 0)
    if not self.depth:
      q = q[:, k:]
    q = blocks.layer_norm("norm")(q)
    return blocks.dense(self.dim, self.dtype_mm, "head")(q)
