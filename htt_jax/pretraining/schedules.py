"""Step-indexed schedules: the learning rate and the alignment weight alpha_t."""

from __future__ import annotations

import jax.numpy as jnp
import optax


def learning_rate(optim_cfg, total_steps: int) -> optax.Schedule:
  """Linear warm-up from init_lr to peak_lr, cosine back to end_lr at total_steps (paper A.1)."""
  warmup = min(optim_cfg.warmup_steps, max(total_steps - 1, 0))
  return optax.warmup_cosine_decay_schedule(
      init_value=optim_cfg.init_lr, peak_value=optim_cfg.peak_lr, warmup_steps=warmup,
      decay_steps=max(total_steps, warmup + 1), end_value=optim_cfg.end_lr)


def align_weight(step, *, weight_max: float, hold_steps: int, ramp_steps: int):
  """alpha_t: 0 for `hold_steps`, then linear to `weight_max` over `ramp_steps`, then flat."""
  t = jnp.asarray(step, jnp.float32) - hold_steps
  if ramp_steps <= 0:
    frac = (t >= 0).astype(jnp.float32)
  else:
    frac = jnp.clip(t / ramp_steps, 0.0, 1.0)
  return jnp.float32(weight_max) * frac
