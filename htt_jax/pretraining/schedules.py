"""Step-indexed schedules: the learning rate and the alignment weight alpha_t."""

from __future__ import annotations

import jax.numpy as jnp
import optax


def _warmup_cosine(init: float, peak: float, warmup: int, steps: int, end: float) -> optax.Schedule:
  """optax's warm-up and cosine over `steps`, the warm-up clipped to leave a decay step."""
  warmup = min(warmup, max(steps - 1, 0))
  return optax.warmup_cosine_decay_schedule(init_value=init, peak_value=peak, warmup_steps=warmup,
                                            decay_steps=max(steps, warmup + 1), end_value=end)


def learning_rate(optim_cfg, total_steps: int) -> optax.Schedule:
  """Linear warm-up from init_lr to peak_lr, cosine back to end_lr at total_steps (paper A.1).

  With `optim_cfg.restart_step` k > 0 the schedule restarts at step k: a linear warm-up from the
  first schedule's value at k to `restart_peak_lr` over `restart_warmup_steps`, then a cosine
  down to end_lr at total_steps (steps before k are unchanged)."""
  first = _warmup_cosine(optim_cfg.init_lr, optim_cfg.peak_lr, optim_cfg.warmup_steps,
                         total_steps, optim_cfg.end_lr)
  k = int(optim_cfg.get("restart_step", 0))  # adaptation's optimiser configs have no restart
  if not k:
    return first
  second = _warmup_cosine(float(first(k)), optim_cfg.restart_peak_lr,
                          int(optim_cfg.restart_warmup_steps), total_steps - k, optim_cfg.end_lr)
  return optax.join_schedules([first, second], boundaries=[k])


def align_weight(step, *, weight_max: float, hold_steps: int, ramp_steps: int):
  """alpha_t: 0 for `hold_steps`, then linear to `weight_max` over `ramp_steps`, then flat."""
  t = jnp.asarray(step, jnp.float32) - hold_steps
  if ramp_steps <= 0:
    frac = (t >= 0).astype(jnp.float32)
  else:
    frac = jnp.clip(t / ramp_steps, 0.0, 1.0)
  return jnp.float32(weight_max) * frac
