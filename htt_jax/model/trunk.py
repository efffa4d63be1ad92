"""The shared trunk T: self-attention blocks over any sensor's tokens; no CLS token."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from htt_jax.model import blocks


class Trunk(nn.Module):
  """tokens_BxLxD -> tokens_BxLxD (same sequence, final layer norm)."""

  dim: int
  depth: int
  num_heads: int
  mlp_ratio: float = 4.0
  dtype_mm: Any = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxD):
    for i in range(self.depth):
      x_BxLxD = blocks.Block(self.dim, self.num_heads, self.mlp_ratio, self.dtype_mm,
                             name=f"block{i}")(x_BxLxD)
    return blocks.layer_norm("norm")(x_BxLxD)
