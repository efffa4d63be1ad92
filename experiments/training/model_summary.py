"""What a config costs: parameters per module group, analytic and XLA FLOPs of one step."""

from __future__ import annotations

import time

import jax

from htt_jax.model.htt import HTT, ModelConfig, param_counts
from htt_jax.pretraining import flops, optimizer
from htt_jax.pretraining import train_step as ts
from htt_jax.pretraining.synthetic_batch import synthetic_batch


def build_model(cfg) -> HTT:
  """The run's model: its sensors, pairs and architecture, and the MAE mask ratios it sets."""
  ratios = {f: r for f, r in cfg.get("mae_mask_ratio", {}).items() if r}
  return HTT.create(ModelConfig.from_config(cfg.model), cfg.sensors, cfg.pairs, mae_mask_ratio=ratios)


def xla_flops(compiled) -> float:
  analysis = compiled.cost_analysis()
  if isinstance(analysis, (list, tuple)):
    analysis = analysis[0]
  return float(analysis.get("flops", float("nan")))


def summarize(cfg, *, run: bool = True) -> dict:
  model = build_model(cfg)
  tx = optimizer.make_optimizer(cfg.optim, cfg.total_steps)
  state = jax.eval_shape(lambda: ts.init_state(model, tx, jax.random.key(cfg.seed)))
  out = {
      "batch_size": cfg.batch_size,
      "params": param_counts(state.params),
      "tokens_per_sensor": {s.name: model.num_tokens(s.name) for s in model.specs},
      "analytic_flops": flops.step_flops(model, cfg.batch_size),
      "analytic_flops_alpha0": flops.step_flops(model, cfg.batch_size, with_align=False),
  }
  if run:
    state = ts.init_state(model, tx, jax.random.key(cfg.seed))
    batch = synthetic_batch(model, cfg.batch_size)
    step = jax.jit(ts.make_train_step(model, tx, cfg), donate_argnums=(0,))
    start = time.perf_counter()
    compiled = step.lower(state, batch, jax.random.key(0)).compile()
    out["compile_s"] = time.perf_counter() - start
    out["xla_flops"] = xla_flops(compiled)
    state = state.replace(step=state.step + cfg.align_hold_steps + 1)  # alpha > 0: full step
    state, metrics = compiled(state, batch, jax.random.key(0))
    out["loss"] = float(metrics["loss"])
  return out
