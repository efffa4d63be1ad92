"""Behaviour cloning of the ACT policy: L1 on the action chunk, padding past an episode's end
masked, AdamW (Optax), one jitted step; deterministic for a seed.

The step draws its batch inside jit from the whole (small) demonstration set with
`fold_in(seed, step)`, so the run is a pure function of (data, config, seed).
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from experiments.policy.act import ACT, PolicyConfig
from experiments.policy.data import DemoSet


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Optimisation of one policy.

  Attributes:
    steps: optimiser steps.
    batch_size: frames per step (drawn uniformly with replacement).
    lr: peak learning rate (linear warm-up, cosine decay to lr / 10).
    warmup_steps: warm-up length.
    weight_decay: AdamW's decoupled weight decay.
    clip_norm: global gradient-norm clip (0: none).
    log_every: steps between fetched losses.
  """

  steps: int = 1000
  batch_size: int = 64
  lr: float = 3e-4
  warmup_steps: int = 100
  weight_decay: float = 1e-4
  clip_norm: float = 1.0
  log_every: int = 100


def l1_chunk_loss(pred_BxKxA, target_BxKxA, mask_BxK):
  """Mean |pred - target| over the real (unpadded) entries of the chunks."""
  err = jnp.abs(pred_BxKxA - target_BxKxA) * mask_BxK[..., None]
  return err.sum() / jnp.maximum(mask_BxK.sum() * pred_BxKxA.shape[-1], 1.0)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
  warmup = max(cfg.warmup_steps, 1)
  schedule = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, warmup, max(cfg.steps, warmup + 1),
                                                end_value=cfg.lr / 10)
  adamw = optax.adamw(schedule, weight_decay=cfg.weight_decay)
  return optax.chain(optax.clip_by_global_norm(cfg.clip_norm), adamw) if cfg.clip_norm > 0 else adamw


@functools.lru_cache(maxsize=16)
def _functions(action_dim: int, policy_cfg: PolicyConfig, cfg: TrainConfig):
  """(init, step, predict), jitted once per architecture and optimisation config."""
  model = ACT(action_dim, policy_cfg)
  optimizer = make_optimizer(cfg)

  def init(key, example):
    params = model.init(key, example)["params"]
    return params, optimizer.init(params)

  def step(state, data, num_frames, key, i):
    params, opt_state = state
    idx = jax.random.randint(jax.random.fold_in(key, i), (cfg.batch_size,), 0, num_frames)
    batch = jax.tree.map(lambda x: x[idx], data)

    def loss_fn(p):
      pred = model.apply({"params": p}, batch["features"])
      return l1_chunk_loss(pred, batch["targets"], batch["mask"])

    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return (optax.apply_updates(params, updates), opt_state), loss

  def predict(params, features):
    return model.apply({"params": params}, features)

  return jax.jit(init), jax.jit(step, donate_argnums=(0,)), jax.jit(predict)


def predictor(action_dim: int, policy_cfg: PolicyConfig, cfg: TrainConfig, params):
  """features (normalised) -> numpy action chunks [n, K, A]."""
  predict = _functions(action_dim, policy_cfg, cfg)[2]
  return lambda features: np.asarray(predict(params, features))


@dataclasses.dataclass
class TrainResult:
  params: dict
  losses: list  # [(step, loss of that step)] every log_every steps, and the last step
  seconds: float
  first_step_seconds: float | None = None  # init + the first step (compiles included)


def train_policy(data: DemoSet, action_dim: int, policy_cfg: PolicyConfig, cfg: TrainConfig, seed: int,
                 log=None) -> TrainResult:
  """Trains one policy on all frames of `data` from `seed` (initialisation and batch order)."""
  if data.targets_NxKxA.shape[1] != policy_cfg.chunk:
    raise ValueError(f"targets of chunk {data.targets_NxKxA.shape[1]}, policy chunk {policy_cfg.chunk}")
  init, step, _ = _functions(action_dim, policy_cfg, cfg)
  t0 = time.perf_counter()
  key = jax.random.key(seed)
  arrays = {"features": data.features, "targets": data.targets_NxKxA, "mask": data.mask_NxK.astype(np.float32)}
  # Padded to a power of two (never drawn: indices < num_frames), so data sets of similar size share
  # one compiled step.
  num_frames = len(data)
  padded = 1 << max(num_frames - 1, 0).bit_length()
  arrays = jax.device_put(jax.tree.map(
      lambda x: np.concatenate([x, np.zeros((padded - num_frames,) + x.shape[1:], x.dtype)]), arrays))
  state = init(jax.random.fold_in(key, 0), jax.tree.map(lambda x: x[:1], arrays["features"]))
  batch_key = jax.random.fold_in(key, 1)
  losses = []
  first_step_seconds = None
  for i in range(cfg.steps):
    state, loss = step(state, arrays, np.int32(num_frames), batch_key, i)
    if i == 0:
      first_step_seconds = time.perf_counter() - t0  # with init: the compiles, where not cached yet
    if i % cfg.log_every == 0 or i == cfg.steps - 1:
      losses.append((i, float(loss)))
      if not np.isfinite(losses[-1][1]):
        raise FloatingPointError(f"policy training (seed {seed}): L1 loss {losses[-1][1]} at step {i}")
      if log:
        log(f"    step {i + 1}/{cfg.steps}: L1 {losses[-1][1]:.4f}")
  params = jax.tree.map(np.asarray, state[0])
  return TrainResult(params=params, losses=losses, seconds=time.perf_counter() - t0,
                     first_step_seconds=first_step_seconds)
