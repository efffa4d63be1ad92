"""Sensor-specific encoders E_i: patch projection + fixed positions + transformer blocks."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from htt_jax.model import blocks, positions
from htt_jax.sensors import SensorSpec


class Encoder(nn.Module):
  """Embeds the tokens `ids` of one sensor's window.

  __call__(patches_BxKxP, ids_BxK) -> tokens_BxKxD, where patches are the raw patch values of
  the tokens named by ids (visible tokens for MAE, all tokens for the full pass); with
  out_norm, layer-normalised (`ModelConfig.encoder_out_norm`).
  """

  spec: SensorSpec
  image_size: int | None
  dim: int
  depth: int
  num_heads: int
  mlp_ratio: float = 4.0
  dtype_mm: Any = jnp.float32
  out_norm: bool = False

  @nn.compact
  def __call__(self, patches_BxKxP, ids_BxK):
    pos_NxD = jnp.asarray(positions.for_sensor(self.spec, self.image_size, self.dim))
    x = blocks.dense(self.dim, self.dtype_mm, "patch_embed")(patches_BxKxP)
    x = x + pos_NxD[ids_BxK]
    for i in range(self.depth):
      x = blocks.Block(self.dim, self.num_heads, self.mlp_ratio, self.dtype_mm, name=f"block{i}")(x)
    if self.out_norm:
      x = blocks.layer_norm("out_norm")(x)
    return x
