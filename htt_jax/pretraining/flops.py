"""Analytic matmul FLOPs of one pretraining step (DESIGN §4 "FLOP accounting").

Counts 2*m*n*k for every matmul the step performs: forward everywhere, plus twice the forward
for the parts that receive gradients (encoder calls under stop_gradient have no backward), except
the patch projection, whose input is data: its backward is the weight gradient alone (1x).
Layer norms, softmax and elementwise work are not counted (MFU convention).

`jaxpr_matmul_flops` counts the same quantity from a traced function (every dot_general of its
jaxpr), which is how tests/test_flops.py proves the formula equals what the code does.
"""

from __future__ import annotations

import math
from typing import Callable

import jax

from htt_jax.model import tokenizers
from htt_jax.model.htt import HTT


def block_flops(tokens: int, dim: int, mlp_ratio: float, context: int | None = None,
                queries: int | None = None) -> float:
  """Forward FLOPs of a self-attention block, or of the predictor's decoder block if `context`
  (number of source tokens) is given; `queries`: only that many rows are computed (a last block's
  `query_start`), keys and values still from all `tokens`."""
  hidden = int(dim * mlp_ratio)
  q = tokens if queries is None else queries
  f = 4 * q * dim * dim + 4 * tokens * dim * dim + 4 * q * tokens * dim  # q + out, k + v, QK^T and AV
  if context is not None:
    f += 4 * q * dim * dim + 4 * context * dim * dim + 4 * q * context * dim
  return f + 4 * q * dim * hidden


def _stack_flops(depth: int, tokens: int, out_rows: int, dim: int, mlp_ratio: float,
                 context: int | None = None) -> float:
  """A decoder's or predictor's blocks: the last computes only the `out_rows` its head reads."""
  if depth == 0:
    return 0.0
  return ((depth - 1) * block_flops(tokens, dim, mlp_ratio, context)
          + block_flops(tokens, dim, mlp_ratio, context, queries=out_rows))


def step_flops(model: HTT, batch_size: int, *, with_align: bool = True) -> dict[str, float]:
  """FLOPs per step for `batch_size` paired samples split evenly over the model's pairs."""
  c = model.config
  d, r = c.dim, c.mlp_ratio
  per_pair = batch_size // len(model.pairs)
  fwd_grad = 0.0  # forward FLOPs of parts that get gradients (counted 3x)
  fwd_only = 0.0  # forward FLOPs of stop-gradient parts (counted 1x)
  fwd_weight_grad = 0.0  # patch projections of data (counted 2x: forward + weight gradient)

  def patch_embed(sensor, tokens):
    return 2 * tokens * model.spec(sensor).patch_dim() * d

  def encoder(sensor, tokens):
    return patch_embed(sensor, tokens) + c.encoder_depth(model.spec(sensor)) * block_flops(tokens, d, r)

  def trunk(tokens):
    return c.trunk_depth * block_flops(tokens, d, r)

  for pair in model.pairs:
    for s in pair:
      spec, n = model.spec(s), model.num_tokens(s)
      m = tokenizers.num_masked(n, spec.mae_mask_ratio)
      k = n - m
      decoder = 2 * k * d * d + _stack_flops(c.decoder_depth, n, m, d, r) + 2 * m * d * spec.patch_dim()
      fwd_grad += per_pair * (encoder(s, k) - patch_embed(s, k) + trunk(k) + decoder)
      fwd_weight_grad += per_pair * patch_embed(s, k)
      if with_align:
        fwd_only += per_pair * encoder(s, n)  # full pass under stop_gradient
        fwd_grad += per_pair * trunk(n)
    if with_align:
      for src, tgt in ((pair[0], pair[1]), (pair[1], pair[0])):
        n_t, n_s = model.num_tokens(tgt), model.num_tokens(src)
        m = tokenizers.num_masked(n_t, model.spec(tgt).target_mask_ratio)
        k = n_t - m
        fwd_only += per_pair * encoder(tgt, k)
        predictor = (2 * n_s * d * d + 2 * k * d * d + _stack_flops(c.predictor_depth, n_t, m, d, r, context=n_s)
                     + 2 * m * d * d)
        fwd_grad += per_pair * (trunk(k) + predictor)
  forward = fwd_grad + fwd_only + fwd_weight_grad
  backward = 2 * fwd_grad + fwd_weight_grad
  return {"forward": forward, "backward": backward, "total": forward + backward}


def _dot_flops(eqn) -> int:
  (lhs_contract, rhs_contract), (_, rhs_batch) = eqn.params["dimension_numbers"]
  lhs, rhs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
  rhs_free = [n for i, n in enumerate(rhs) if i not in rhs_contract and i not in rhs_batch]
  return 2 * math.prod(lhs) * math.prod(rhs_free)  # lhs = batch x free x contracting


def _sub_jaxprs(eqn):
  for key, value in eqn.params.items():
    for v in value if isinstance(value, (tuple, list)) else (value,):
      jaxpr = getattr(v, "jaxpr", v)  # ClosedJaxpr -> Jaxpr
      if hasattr(jaxpr, "eqns"):
        yield key, jaxpr


def count_jaxpr_matmul_flops(jaxpr) -> int:
  """2*m*n*k summed over every dot_general of a jaxpr, nested calls included. Of a `cond`
  only the most expensive branch counts (the step's alpha_t > 0 branch); a `while` body
  counts once."""
  total = 0
  for eqn in jaxpr.eqns:
    if eqn.primitive.name == "dot_general":
      total += _dot_flops(eqn)
      continue
    subs = [(k, j) for k, j in _sub_jaxprs(eqn) if k != "cond_jaxpr"]
    if eqn.primitive.name == "cond":
      total += max(count_jaxpr_matmul_flops(j) for _, j in subs)
    else:
      total += sum(count_jaxpr_matmul_flops(j) for _, j in subs)
  return total


def jaxpr_matmul_flops(fn: Callable, *args) -> int:
  """Matmul FLOPs of `fn(*args)` as traced (args may be jax.ShapeDtypeStructs)."""
  return count_jaxpr_matmul_flops(jax.make_jaxpr(fn)(*args).jaxpr)
