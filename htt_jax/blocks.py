"""Transformer blocks: pre-norm self-attention blocks and the predictor's decoder block.

Matmuls run in `dtype_mm` (float32 or bfloat16) with float32 parameters; layer norms and the
attention softmax run in float32 (`jax.nn.dot_product_attention` upcasts its logits).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any

_kernel_init = nn.initializers.xavier_uniform()


def dense(features, dtype_mm, name, axis=-1):
  return nn.DenseGeneral(features, axis=axis, dtype=dtype_mm, kernel_init=_kernel_init,
                         bias_init=nn.initializers.zeros, name=name)


def layer_norm(name):
  return nn.LayerNorm(epsilon=1e-6, dtype=jnp.float32, name=name)


class Attention(nn.Module):
  """Multi-head attention of queries [B, Lq, D] over keys/values [B, Lk, D]."""

  dim: int
  num_heads: int
  dtype_mm: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxD, context_BxSxD):
    head_dim = self.dim // self.num_heads
    shape = (self.num_heads, head_dim)
    q = dense(shape, self.dtype_mm, "query")(x_BxLxD)
    k = dense(shape, self.dtype_mm, "key")(context_BxSxD)
    v = dense(shape, self.dtype_mm, "value")(context_BxSxD)
    out_BxLxHxK = jax.nn.dot_product_attention(q, k, v)
    return dense(self.dim, self.dtype_mm, "out", axis=(-2, -1))(out_BxLxHxK)


class Mlp(nn.Module):
  dim: int
  mlp_ratio: float = 4.0
  dtype_mm: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    x = dense(int(self.dim * self.mlp_ratio), self.dtype_mm, "fc1")(x)
    x = nn.gelu(x, approximate=False)
    return dense(self.dim, self.dtype_mm, "fc2")(x)


class Block(nn.Module):
  """ViT block: x + Attn(LN(x)); x + MLP(LN(x))."""

  dim: int
  num_heads: int
  mlp_ratio: float = 4.0
  dtype_mm: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxD):
    y = layer_norm("norm1")(x_BxLxD)
    x_BxLxD = x_BxLxD + Attention(self.dim, self.num_heads, self.dtype_mm, name="attn")(y, y)
    y = layer_norm("norm2")(x_BxLxD)
    return x_BxLxD + Mlp(self.dim, self.mlp_ratio, self.dtype_mm, name="mlp")(y)


class CrossBlock(nn.Module):
  """Transformer decoder block (DESIGN §3): self-attention over the queries, cross-attention
  from the queries to the source tokens, then an MLP."""

  dim: int
  num_heads: int
  mlp_ratio: float = 4.0
  dtype_mm: Dtype = jnp.float32

  @nn.compact
  def __call__(self, q_BxLxD, source_BxSxD):
    y = layer_norm("norm1")(q_BxLxD)
    q_BxLxD = q_BxLxD + Attention(self.dim, self.num_heads, self.dtype_mm, name="self_attn")(y, y)
    y = layer_norm("norm2")(q_BxLxD)
    s = layer_norm("norm_source")(source_BxSxD)
    q_BxLxD = q_BxLxD + Attention(self.dim, self.num_heads, self.dtype_mm, name="cross_attn")(y, s)
    y = layer_norm("norm3")(q_BxLxD)
    return q_BxLxD + Mlp(self.dim, self.mlp_ratio, self.dtype_mm, name="mlp")(y)
