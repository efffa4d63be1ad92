"""Transformer blocks: pre-norm self-attention blocks and the predictor's decoder block.

Matmuls run in `dtype_mm` (float32 or bfloat16) with float32 parameters; layer norms and the
attention softmax run in float32.

`attention` is softmax(q k^T / sqrt(K)) v with a hand-written backward (`jax.custom_vjp`) that
makes fewer passes over the [B, H, L, S] scores than autodiff of `jax.nn.dot_product_attention`:
the scale is applied to q, the probabilities are normalised on the [B, L, H, K] output instead of
on the scores, and the backward forms dS = P * (dP - rowsum(dO * O)) in one elementwise pass. At
the paper's 392 tokens the scores are 6x the size of the activations; the step's speed-up is
measured in BUILD_NOTES.md.

Parameters keep the layout of separate `nn.DenseGeneral` query / key / value projections
({'query': {'kernel': [D, H, K], 'bias': [H, K]}, ...}), but projections that read the same
input run as one matmul: q, k, v of self-attention, k, v of cross-attention (fewer, larger
matmuls; measured in BUILD_NOTES.md).

query_start: `Block(...)(x, query_start=s)` returns only rows s: of the sequence (keys and values
still come from every row): a decoder's or predictor's last block computes only the rows its head
reads, without changing any value the step reads.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Dtype = Any

_kernel_init = nn.initializers.xavier_uniform()


def dense(features, dtype_mm, name, axis=-1):
  return nn.DenseGeneral(features, axis=axis, dtype=dtype_mm, kernel_init=_kernel_init,
                         bias_init=nn.initializers.zeros, name=name)


def layer_norm(name):
  return nn.LayerNorm(epsilon=1e-6, dtype=jnp.float32, name=name)


class Projection(nn.Module):
  """The parameters of `nn.DenseGeneral(shape)` over a last axis of `in_dim` (same names, shapes
  and initial values), returned instead of applied so several can share one matmul."""

  shape: tuple[int, ...]
  in_dim: int

  @nn.compact
  def __call__(self):
    def kernel_init(rng, shape, dtype=jnp.float32):  # as DenseGeneral: init flat, then reshape
      return _kernel_init(rng, (shape[0], int(np.prod(shape[1:]))), dtype).reshape(shape)

    kernel = self.param("kernel", kernel_init, (self.in_dim,) + self.shape)
    bias = self.param("bias", nn.initializers.zeros, self.shape)
    return kernel, bias


def project(x_BxLxD, projections, dtype_mm):
  """x @ [W_1 | W_2 | ...] + [b_1 | ...] as one matmul -> one [B, L, *shape] array per projection."""
  kernels = jnp.stack([k for k, _ in projections], axis=1).astype(dtype_mm)  # D, P, H, K
  biases = jnp.stack([b for _, b in projections], axis=0).astype(dtype_mm)  # P, H, K
  y = jnp.einsum("bld,dphk->blphk", x_BxLxD.astype(dtype_mm), kernels) + biases
  return [y[:, :, i] for i in range(len(projections))]


class Attention(nn.Module):
  """Multi-head attention of queries [B, Lq, D] over keys/values [B, Lk, D] (context), or over
  the queries themselves when no context is given (self-attention)."""

  dim: int
  num_heads: int
  dtype_mm: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxD, context_BxSxD=None):
    head_dim = self.dim // self.num_heads
    shape = (self.num_heads, head_dim)
    d_in = x_BxLxD.shape[-1]
    q_p, k_p, v_p = (Projection(shape, d_in, name=n)() for n in ("query", "key", "value"))
    if context_BxSxD is None:  # self-attention: q, k, v in one matmul
      q, k, v = project(x_BxLxD, (q_p, k_p, v_p), self.dtype_mm)
    else:
      (q,) = project(x_BxLxD, (q_p,), self.dtype_mm)
      k, v = project(context_BxSxD, (k_p, v_p), self.dtype_mm)
    out_BxLxHxK = attention(q, k, v)
    return dense(self.dim, self.dtype_mm, "out", axis=(-2, -1))(out_BxLxHxK)


ATTENTION_SCOPE = "softmax_attention"  # names the ops of both passes (benchmarks.step_profile)


def _scale(head_dim: int) -> float:
  return head_dim ** -0.5


@jax.custom_vjp
def attention(q_BxLxHxK, k_BxSxHxK, v_BxSxHxK):
  """softmax(q k^T / sqrt(K)) v per head -> [B, L, H, K] (the function of
  `jax.nn.dot_product_attention(q, k, v)`); scores and softmax in float32."""
  return _attention_fwd(q_BxLxHxK, k_BxSxHxK, v_BxSxHxK)[0]


def _attention_fwd(q, k, v):
  with jax.named_scope(ATTENTION_SCOPE):
    qs = q * np.asarray(_scale(q.shape[-1]), q.dtype)  # on q: L x K values, not L x S scores
    s_BxHxLxS = jnp.einsum("blhk,bshk->bhls", qs, k, preferred_element_type=jnp.float32)
    p = jnp.exp(s_BxHxLxS - jnp.max(s_BxHxLxS, axis=-1, keepdims=True))  # unnormalised
    inv_sum_BxLxHx1 = 1.0 / jnp.sum(p, axis=-1).transpose(0, 2, 1)[..., None]
    o = jnp.einsum("bhls,bshk->blhk", p.astype(v.dtype), v, preferred_element_type=jnp.float32)
    o = (o * inv_sum_BxLxHx1).astype(q.dtype)
  return o, (qs, k, v, p, inv_sum_BxLxHx1, o)


def _attention_bwd(residuals, do_BxLxHxK):
  qs, k, v, p, inv_sum, o = residuals
  # With P = p / sum the normalised probabilities: dV = P^T dO, dP = dO V^T, and the softmax
  # backward dS = P * (dP - rowsum(dO * O)); the 1/sum is folded into dO and into that pass.
  with jax.named_scope(ATTENTION_SCOPE):
    do_scaled = (do_BxLxHxK.astype(jnp.float32) * inv_sum).astype(v.dtype)
    dv = jnp.einsum("bhls,blhk->bshk", p.astype(v.dtype), do_scaled,
                    preferred_element_type=jnp.float32).astype(v.dtype)
    dp = jnp.einsum("blhk,bshk->bhls", do_BxLxHxK, v, preferred_element_type=jnp.float32)
    row = jnp.sum(do_BxLxHxK.astype(jnp.float32) * o.astype(jnp.float32), axis=-1)  # B, L, H
    ds = p * (dp - row.transpose(0, 2, 1)[..., None]) * inv_sum.transpose(0, 2, 1, 3)
    ds = ds.astype(k.dtype)
    dq = jnp.einsum("bhls,bshk->blhk", ds, k, preferred_element_type=jnp.float32)
    dq = (dq * _scale(qs.shape[-1])).astype(qs.dtype)
    dk = jnp.einsum("bhls,blhk->bshk", ds, qs, preferred_element_type=jnp.float32).astype(k.dtype)
  return dq, dk, dv


attention.defvjp(_attention_fwd, _attention_bwd)


def gelu(x):
  """Exact (erf) GELU as 0.5 x (1 + erf(x / sqrt 2)): the same function as
  `nn.gelu(approximate=False)`, which XLA lowers through erfc at twice the cost on CPU."""
  return 0.5 * x * (1.0 + jax.lax.erf(x * np.asarray(1 / np.sqrt(2), x.dtype)))


class Mlp(nn.Module):
  dim: int
  mlp_ratio: float = 4.0
  dtype_mm: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    x = dense(int(self.dim * self.mlp_ratio), self.dtype_mm, "fc1")(x)
    x = gelu(x)
    return dense(self.dim, self.dtype_mm, "fc2")(x)


class Block(nn.Module):
  """ViT block: x + Attn(LN(x)); x + MLP(LN(x)).

  __call__(x_BxLxD) -> [B, L, D]; (x_BxLxD, query_start=s) -> rows s: only, [B, L - s, D].
  """

  dim: int
  num_heads: int
  mlp_ratio: float = 4.0
  dtype_mm: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxD, query_start: int = 0):
    y = layer_norm("norm1")(x_BxLxD)
    attn = Attention(self.dim, self.num_heads, self.dtype_mm, name="attn")
    if query_start:  # rows query_start: only; their keys and values still come from every row
      x_BxLxD = x_BxLxD[:, query_start:] + attn(y[:, query_start:], y)
    else:
      x_BxLxD = x_BxLxD + attn(y)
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
  def __call__(self, q_BxLxD, source_BxSxD, query_start: int = 0):
    """-> [B, L - query_start, D]: the queries' rows query_start: (all of them by default)."""
    y = layer_norm("norm1")(q_BxLxD)
    self_attn = Attention(self.dim, self.num_heads, self.dtype_mm, name="self_attn")
    if query_start:  # rows query_start: only; their keys and values still come from every row
      q_BxLxD = q_BxLxD[:, query_start:] + self_attn(y[:, query_start:], y)
    else:
      q_BxLxD = q_BxLxD + self_attn(y)
    y = layer_norm("norm2")(q_BxLxD)
    s = layer_norm("norm_source")(source_BxSxD)
    q_BxLxD = q_BxLxD + Attention(self.dim, self.num_heads, self.dtype_mm, name="cross_attn")(y, s)
    y = layer_norm("norm3")(q_BxLxD)
    return q_BxLxD + Mlp(self.dim, self.mlp_ratio, self.dtype_mm, name="mlp")(y)
