"""AdamW with global-norm clipping (paper appendix "Optimization"; MAE's decay and betas)."""

from __future__ import annotations

import jax
import optax

from htt_jax.pretraining import schedules


def decay_mask(params):
  """Weight decay on matrices only, not on biases, norms or mask tokens (as MAE)."""
  return jax.tree.map(lambda p: p.ndim >= 2, params)


def make_optimizer(optim_cfg, total_steps: int) -> optax.GradientTransformation:
  return optax.chain(
      optax.clip_by_global_norm(optim_cfg.clip_norm),
      optax.adamw(schedules.learning_rate(optim_cfg, total_steps), b1=optim_cfg.b1,
                  b2=optim_cfg.b2, weight_decay=optim_cfg.weight_decay, mask=decay_mask),
  )
