"""The analytic FLOP count (htt_jax/pretraining/flops.py) equals the matmuls the code really performs."""

import jax
import jax.numpy as jnp
import pytest

from experiments.configs import htt_tiny
from experiments.training.model_summary import build_model, xla_flops
from htt_jax.model import blocks
from htt_jax.pretraining import flops, optimizer
from htt_jax.pretraining import train_step as ts
from htt_jax.pretraining.synthetic_batch import synthetic_batch

L, S, D, R = 7, 5, 48, 2.0  # queries, source tokens, width, MLP ratio


def _hand_count_block(tokens, dim, hidden):
  qkv = 3 * 2 * tokens * dim * dim
  out = 2 * tokens * dim * dim
  scores_and_mix = 2 * (2 * tokens * tokens * dim)  # QK^T and AV over all heads
  mlp = 2 * 2 * tokens * dim * hidden
  return qkv + out + scores_and_mix + mlp


def _apply_fn(module, *inputs):
  params = jax.eval_shape(lambda: module.init(jax.random.key(0), *inputs))
  return params, lambda p, *x: module.apply(p, *x)


def test_block_flops_equal_a_hand_count_and_the_traced_block():
  x = jnp.zeros((2, L, D))
  params, fn = _apply_fn(blocks.Block(D, 3, R), x)
  per_sample = _hand_count_block(L, D, int(D * R))
  assert flops.block_flops(L, D, R) == per_sample
  assert flops.jaxpr_matmul_flops(fn, params, x) == 2 * per_sample


def test_cross_block_flops_equal_a_hand_count_and_the_traced_block():
  q, src = jnp.zeros((1, L, D)), jnp.zeros((1, S, D))
  params, fn = _apply_fn(blocks.CrossBlock(D, 3, R), q, src)
  cross = 2 * L * D * D + 2 * 2 * S * D * D + 2 * L * D * D + 2 * 2 * L * S * D  # q, kv, out, QK/AV
  per_sample = _hand_count_block(L, D, int(D * R)) + cross
  assert flops.block_flops(L, D, R, context=S) == per_sample
  assert flops.jaxpr_matmul_flops(fn, params, q, src) == per_sample


@pytest.fixture(scope="module")
def tiny():
  cfg = htt_tiny.get_config()
  model = build_model(cfg)
  tx = optimizer.make_optimizer(cfg.optim, cfg.total_steps)
  state = jax.eval_shape(lambda: ts.init_state(model, tx, jax.random.key(0)))
  batch = jax.tree.map(jnp.asarray, synthetic_batch(model, cfg.batch_size))
  return cfg, model, tx, state, batch


def test_step_flops_equal_the_matmuls_of_the_traced_step(tiny):
  cfg, model, tx, state, batch = tiny
  step = ts.make_train_step(model, tx, cfg)
  traced = flops.jaxpr_matmul_flops(step, state, batch, jax.random.key(0))  # cond: the alpha > 0 branch
  assert traced == flops.step_flops(model, cfg.batch_size)["total"]


def test_alpha_zero_flops_equal_the_traced_mae_objective(tiny):
  cfg, model, _, state, batch = tiny
  x = ts.flatten_batch(model, batch)
  mae = lambda p: sum(ts.mae_losses(model, p, x, jax.random.key(1)).values())
  expected = flops.step_flops(model, cfg.batch_size, with_align=False)
  assert flops.jaxpr_matmul_flops(mae, state.params) == expected["forward"]
  assert flops.jaxpr_matmul_flops(jax.grad(mae), state.params) == expected["total"]


def test_analytic_block_flops_are_within_a_sane_factor_of_xla_cost_analysis():
  x = jnp.zeros((4, 16, D))
  module = blocks.Block(D, 3, R)
  params = module.init(jax.random.key(0), x)
  loss = lambda p: jnp.sum(module.apply(p, x) ** 2)
  compiled = jax.jit(jax.grad(loss)).lower(params).compile()
  analytic = 3 * 4 * flops.block_flops(16, D, R)  # forward + twice for the backward
  # XLA also counts elementwise work (layer norm, softmax, GELU), so it is somewhat larger.
  assert 0.9 <= xla_flops(compiled) / analytic <= 1.6, (xla_flops(compiled), analytic)
