"""Analytic matmul FLOPs of one pretraining step (DESIGN §4 "FLOP accounting").

Counts 2*m*n*k for every matmul the step performs: forward everywhere, plus twice the forward
for the parts that receive gradients (encoder calls under stop_gradient have no backward).
Layer norms, softmax and elementwise work are not counted (MFU convention).
"""

from __future__ import annotations

from htt_jax import tokenizers
from htt_jax.model import HTT


def block_flops(tokens: int, dim: int, mlp_ratio: float, context: int | None = None) -> float:
  """Forward FLOPs of a self-attention block, or of the predictor's decoder block if `context`
  (number of source tokens) is given."""
  hidden = int(dim * mlp_ratio)
  f = 8 * tokens * dim * dim + 4 * tokens * tokens * dim  # qkv + out projections, QK^T and AV
  if context is not None:
    f += 4 * tokens * dim * dim + 4 * context * dim * dim + 4 * tokens * context * dim
  return f + 4 * tokens * dim * hidden


def step_flops(model: HTT, batch_size: int, *, with_align: bool = True) -> dict[str, float]:
  """FLOPs per step for `batch_size` paired samples split evenly over the model's pairs."""
  c = model.config
  d, r = c.dim, c.mlp_ratio
  per_pair = batch_size // len(model.pairs)
  fwd_grad = 0.0  # forward FLOPs of parts that get gradients (counted 3x)
  fwd_only = 0.0  # forward FLOPs of stop-gradient parts (counted 1x)

  def encoder(sensor, tokens):
    spec = model.spec(sensor)
    return 2 * tokens * spec.patch_dim() * d + c.encoder_depth(spec) * block_flops(tokens, d, r)

  def trunk(tokens):
    return c.trunk_depth * block_flops(tokens, d, r)

  for pair in model.pairs:
    for s in pair:
      spec, n = model.spec(s), model.num_tokens(s)
      m = tokenizers.num_masked(n, spec.mae_mask_ratio)
      k = n - m
      decoder = 2 * k * d * d + c.decoder_depth * block_flops(n, d, r) + 2 * m * d * spec.patch_dim()
      fwd_grad += per_pair * (encoder(s, k) + trunk(k) + decoder)
      if with_align:
        fwd_only += per_pair * encoder(s, n)  # full pass under stop_gradient
        fwd_grad += per_pair * trunk(n)
    if with_align:
      for src, tgt in ((pair[0], pair[1]), (pair[1], pair[0])):
        n_t, n_s = model.num_tokens(tgt), model.num_tokens(src)
        m = tokenizers.num_masked(n_t, model.spec(tgt).target_mask_ratio)
        k = n_t - m
        fwd_only += per_pair * encoder(tgt, k)
        predictor = (2 * n_s * d * d + 2 * k * d * d + c.predictor_depth * block_flops(n_t, d, r, context=n_s)
                     + 2 * m * d * d)
        fwd_grad += per_pair * (trunk(k) + predictor)
  forward = fwd_grad + fwd_only
  return {"forward": forward, "backward": 2 * fwd_grad, "total": forward + 2 * fwd_grad}
