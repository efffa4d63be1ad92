"""Training one probe: a linear head on frozen embeddings, or E_i + T + an MLP head finetuned.

  linear:   pooled = mean_n T(E_i(x))_n (or, with pool="meanstd", the mean and standard deviation
            over tokens concatenated), computed once with the frozen backbone; the features
            are standardised with the training fold's statistics and a linear head is trained
            with mini-batch AdamW, the whole loop one jitted `lax.scan`. With a weight-decay grid
            one head is trained per value and the one with the best validation-fold metric is
            reported on the test fold (the standard validated linear probe).
  finetune: encoder, trunk and head trained jointly (the paper's protocol, §5 "Compared
            Methods"); AdamW with warm-up + cosine decay and global-norm clipping.
A seed fixes the batch order, the head's initialisation and (for Scratch) the backbone's random
initialisation. Jitted functions are cached per (model, sensor, task, config), so every method
and seed of a table reuses one compile.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from data_pipelines.augment import TAXEL_GRIDS, dihedral, taxel_dihedral
from experiments.evaluation.probe import metrics as probe_metrics
from experiments.evaluation.probe.data import TaskData
from experiments.evaluation.probe.heads import LinearHead, MLPHead, Task, task_loss
from htt_jax.encode import embed_preprocessed, sensor_params, single_sensor_model
from htt_jax.model.htt import HTT, embed
from htt_jax.pretraining.optimizer import decay_mask

BALANCE = ("none", "weights", "sampling")
AUGMENTS = ("none", "dihedral")
POOLS = ("mean", "meanstd")
# The weight decays a linear probe selects from on the validation fold (AdamW's decoupled decay,
# scaled by the learning rate: at lr 3e-3 over 1,000 steps, 10 shrinks an unused weight ~1e-6-fold,
# 1e-4 not at all).
LINEAR_WEIGHT_DECAYS = (1e-4, 1e-2, 0.1, 1.0, 10.0)


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
  """Optimisation of one probe (the paper gives no downstream hyper-parameters).

  Attributes:
    mode: "linear" (frozen backbone) or "finetune" (E_i + T + head).
    steps: optimiser steps.
    batch_size: windows per step.
    lr: peak learning rate (linear warm-up from 0 over warmup_steps, cosine to 0).
    warmup_steps: warm-up length.
    weight_decay: AdamW decay on matrices (not biases or norms).
    weight_decay_grid: linear only: if not empty, the weight decays to select from on the
      validation fold; `weight_decay` is used only where the data has no validation fold.
    clip_norm: global-norm gradient clipping (0: none).
    class_balance: classification/slip only: "none" (the paper), "weights" (cross-entropy
      weighted by inverse class frequency of the training fold) or "sampling" (batches drawn
      with probability inverse to the class frequency, so classes appear equally often).
    eval_batch: windows per forward pass when embedding.
    head: finetune only: "mlp" (Dense-GELU-Dense, zero-initialised output) or "lp" (LP-FT,
      Kumar et al. 2022: a linear head initialised with the linear probe of the same seed, so
      finetuning starts from the probe's solution; useful when few finetuning steps are
      affordable).
    augment: finetune only: "none", or "dihedral": each training window of a label-invariant
      task (classification, slip) is seen under one of the 8 symmetries of the square (flips
      and quarter turns), drawn per window and step: an optical window's gel image, or a square
      taxel array's grid with each taxel's (x, y) vector turned with it (`TAXEL_GRIDS`). Force
      labels carry the shear's direction, so force windows are never transformed, nor are
      taxel sensors of unknown or non-square grid (the result's `augmented` says whether it
      applied). The label is kept; the physics only roughly (an optical gel's lights and a
      resized 4:3 frame's pixel aspect turn with the image, a taxel's own gain stays put).
    pool: how the head sees the tokens T(E_i(x)): "mean" over tokens (DESIGN §9, the paper), or
      "meanstd": the mean and the standard deviation over tokens, concatenated ([B, 2D]): how
      much each feature varies across the window, an energy blind to where in the window it
      is, which is what the optical sensors' object signal is (the gel image's power spectrum;
      BUILD_NOTES "Pretraining pays off").
    augment_grid, lr_grid: finetune only: if either is not empty, the augmentations and peak
      learning rates (every pair of the two; an empty grid is `augment` / `lr` alone) to select
      from on the validation fold: the first seed trains one model per pair and the pair whose
      validation metric is best is the one every seed reports (`finetune_candidates`). Pairs
      that train the same way (an augmentation this task or sensor never applies) count once.
      Without a validation fold `augment` and `lr` are used.
  """

  mode: str = "finetune"
  steps: int = 300
  batch_size: int = 32
  lr: float = 2e-4
  warmup_steps: int = 30
  weight_decay: float = 0.05
  weight_decay_grid: tuple[float, ...] = ()
  clip_norm: float = 1.0
  class_balance: str = "none"
  eval_batch: int = 64
  head: str = "mlp"
  augment: str = "none"
  pool: str = "mean"
  augment_grid: tuple[str, ...] = ()
  lr_grid: tuple[float, ...] = ()

  def __post_init__(self):
    if self.mode not in ("linear", "finetune"):
      raise ValueError(f"probe mode must be 'linear' or 'finetune', got {self.mode!r}")
    if self.class_balance not in BALANCE:
      raise ValueError(f"class_balance must be one of {BALANCE}, got {self.class_balance!r}")
    if self.augment not in AUGMENTS:
      raise ValueError(f"probe augment must be one of {AUGMENTS}, got {self.augment!r}")
    if any(a not in AUGMENTS for a in self.augment_grid):
      raise ValueError(f"probe augment_grid values must be in {AUGMENTS}, got {self.augment_grid}")
    if any(not lr > 0 for lr in self.lr_grid):
      raise ValueError(f"probe lr_grid values must be > 0, got {self.lr_grid}")
    if (self.augment_grid or self.lr_grid) and self.mode != "finetune":
      raise ValueError("probe augment_grid / lr_grid select a finetuning protocol; for a linear "
                       "probe use weight_decay_grid")
    if self.pool not in POOLS:
      raise ValueError(f"probe pool must be one of {POOLS}, got {self.pool!r}")
    if self.head not in ("mlp", "lp"):
      raise ValueError(f"probe head must be 'mlp' or 'lp', got {self.head!r}")
    if any(not wd >= 0 for wd in self.weight_decay_grid):
      raise ValueError(f"probe weight_decay_grid values must be >= 0, got {self.weight_decay_grid}")
    if self.steps < 1 or self.batch_size < 1:
      raise ValueError(f"probe steps and batch_size must be >= 1, got {self.steps}, {self.batch_size}")


def default_config(mode: str, **overrides) -> ProbeConfig:
  if mode == "linear":
    base = dict(mode="linear", steps=1000, batch_size=256, lr=3e-3, warmup_steps=50,
                weight_decay=1e-4, weight_decay_grid=LINEAR_WEIGHT_DECAYS, clip_norm=0.0)
  else:
    base = dict(mode="finetune")
  base.update({k: v for k, v in overrides.items() if v is not None})
  return ProbeConfig(**base)


def _optimizer(cfg: ProbeConfig) -> optax.GradientTransformation:
  warmup = min(cfg.warmup_steps, cfg.steps - 1)
  schedule = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, warmup, max(cfg.steps, warmup + 1), 0.0)
  parts = [optax.clip_by_global_norm(cfg.clip_norm)] if cfg.clip_norm > 0 else []
  parts.append(optax.adamw(schedule, b1=0.9, b2=0.999, weight_decay=cfg.weight_decay,
                           mask=decay_mask))
  return optax.chain(*parts)


def class_weights(task: Task, y: np.ndarray, balance: str) -> np.ndarray:
  """[K] loss weights: ones, or n / (K n_k) for "weights" (0 for classes absent from training)."""
  k = task.out_dim
  if task.kind == "regress" or balance != "weights":
    return np.ones(k, np.float32)
  counts = np.bincount(y, minlength=k).astype(np.float64)
  w = np.where(counts > 0, counts.sum() / (k * np.maximum(counts, 1)), 0.0)
  return w.astype(np.float32)


def augments(task: Task, spec, cfg: ProbeConfig) -> bool:
  """Whether `cfg.augment` transforms this task's windows of sensor `spec` (ProbeConfig.augment)."""
  return (cfg.augment == "dihedral" and task.name in ("classification", "slip")
          and (spec.is_optical or spec.name in TAXEL_GRIDS))


def finetune_candidates(task: Task, spec, cfg: ProbeConfig) -> list[ProbeConfig]:
  """The finetuning settings `cfg.augment_grid` x `cfg.lr_grid` select from (grids cleared), in
  grid order; one per distinct way of training (`augments` decides whether an augmentation
  applies to this task and sensor). Without grids: [cfg]."""
  out, seen = [], set()
  for augment in cfg.augment_grid or (cfg.augment,):
    for lr in cfg.lr_grid or (cfg.lr,):
      cand = dataclasses.replace(cfg, augment=augment, lr=lr, augment_grid=(), lr_grid=())
      key = (augments(task, spec, cand), lr)
      if key not in seen:
        seen.add(key)
        out.append(cand)
  return out


def augment_batch(spec, x: np.ndarray, norm_stats, rng: np.random.Generator) -> np.ndarray:
  if spec.is_optical:
    return dihedral(x, rng)
  return taxel_dihedral(x, TAXEL_GRIDS[spec.name], norm_stats, rng)


def batch_indices(task: Task, y: np.ndarray, cfg: ProbeConfig, seed: int) -> np.ndarray:
  """[steps, batch] training-window indices: epochs of shuffled windows, or class-balanced draws."""
  rng = np.random.default_rng([seed, 17])
  n = len(y)
  if task.kind == "classify" and cfg.class_balance == "sampling":
    counts = np.bincount(y, minlength=task.out_dim).astype(np.float64)
    p = 1.0 / counts[y]
    return rng.choice(n, size=(cfg.steps, cfg.batch_size), p=p / p.sum())
  need = cfg.steps * cfg.batch_size
  order = np.concatenate([rng.permutation(n) for _ in range(-(-need // n))])
  return order[:need].reshape(cfg.steps, cfg.batch_size)


@dataclasses.dataclass
class Targets:
  """Training targets: class ids, or forces standardised per axis (mean/std of the train fold)."""

  y_train: np.ndarray
  mean: np.ndarray | None = None
  std: np.ndarray | None = None

  @classmethod
  def of(cls, task: Task, y: np.ndarray) -> "Targets":
    if task.kind == "classify":
      return cls(np.asarray(y, np.int32))
    mean, std = y.mean(0), y.std(0) + 1e-6
    return cls(((y - mean) / std).astype(np.float32), mean.astype(np.float32), std.astype(np.float32))

  def decode(self, task: Task, out: np.ndarray) -> np.ndarray:
    """Head outputs -> predicted class ids, or forces in newtons."""
    if task.kind == "classify":
      return np.asarray(out).argmax(-1)
    return np.asarray(out, np.float32) * self.std + self.mean


def metrics_of(data: TaskData, y_pred: np.ndarray, fold: str = "test") -> dict:
  task, y_true = data.task, getattr(data, fold).y
  if task.name == "classification":
    return probe_metrics.classification_metrics(y_true, y_pred, task.out_dim)
  if task.name == "slip":
    return probe_metrics.slip_metrics(y_true, y_pred, data.class_names)
  return probe_metrics.force_metrics(y_true, y_pred)


# --- linear probe -----------------------------------------------------------------------------


@functools.lru_cache(maxsize=32)
def _linear_train_fn(task: Task, cfg: ProbeConfig):
  head, tx = LinearHead(task.out_dim), _optimizer(cfg)

  def train(feats_NxD, y, weights_K, idx_SxB):
    params = head.init(jax.random.key(0), feats_NxD[:1])["params"]

    def body(carry, ids_B):
      params, opt_state = carry
      loss_fn = lambda p: task_loss(task, head.apply({"params": p}, feats_NxD[ids_B]), y[ids_B],
                                    weights_K)
      loss, grads = jax.value_and_grad(loss_fn)(params)
      updates, opt_state = tx.update(grads, opt_state, params)
      return (optax.apply_updates(params, updates), opt_state), loss

    (params, _), losses = jax.lax.scan(body, (params, tx.init(params)), idx_SxB)
    return params, losses

  return jax.jit(train)


def pool_tokens(tokens_BxNxD, pool: str):
  """[B, D] mean over tokens, or [B, 2D] mean and standard deviation ("meanstd")."""
  mean = tokens_BxNxD.mean(axis=1)
  return mean if pool == "mean" else jnp.concatenate([mean, tokens_BxNxD.std(axis=1)], axis=-1)


# One object per pool, so the jitted embedding (cached on it) compiles once per pool.
_POOL_FNS = {pool: functools.partial(pool_tokens, pool=pool) for pool in POOLS}


def pooled_features(model: HTT, params, sensor: str, x: np.ndarray, batch: int, pool: str = "mean") -> np.ndarray:
  return embed_preprocessed(model, params, sensor, x, pool=_POOL_FNS[pool], batch_size=batch)


def train_linear(data: TaskData, feats_train: np.ndarray, feats_test: np.ndarray,
                 cfg: ProbeConfig, seed: int, feats_val: np.ndarray | None = None) -> dict:
  """Linear head on frozen pooled features [n, D]; returns metrics, predictions and losses.

  With `cfg.weight_decay_grid` and a validation fold, one head per weight decay; the best on
  `feats_val` (the validation fold's features) is the one reported, with its `weight_decay` and
  `val_metric`. Without a validation fold (`feats_val` None) `cfg.weight_decay` is used.
  """
  t0 = time.perf_counter()
  if not cfg.weight_decay_grid or feats_val is None:
    run = {**_fit_linear(data, feats_train, feats_test, cfg, seed), "weight_decay": cfg.weight_decay}
  else:
    metric = probe_metrics.HEADLINE[data.task.name][0]
    n_val, runs = len(feats_val), []
    for wd in cfg.weight_decay_grid:
      run = _fit_linear(data, feats_train, np.concatenate([feats_val, feats_test]),
                        dataclasses.replace(cfg, weight_decay=wd, weight_decay_grid=()), seed)
      score = metrics_of(data, run["y_pred"][:n_val], fold="val")[metric]
      runs.append({**run, "y_pred": run["y_pred"][n_val:], "weight_decay": wd, "val_metric": score})
    run = runs[probe_metrics.best_index(data.task.name, [r["val_metric"] for r in runs])]
  return {**run, "metrics": metrics_of(data, run["y_pred"]), "seconds": time.perf_counter() - t0}


def _fit_linear(data: TaskData, feats_train: np.ndarray, feats_eval: np.ndarray, cfg: ProbeConfig,
                seed: int) -> dict:
  """One linear head (weight decay `cfg.weight_decay`) and its predictions for `feats_eval`."""
  task = data.task
  mu, sd = feats_train.mean(0), feats_train.std(0) + 1e-6
  ftr, fev = (feats_train - mu) / sd, (feats_eval - mu) / sd
  targets = Targets.of(task, data.train.y)
  weights = class_weights(task, targets.y_train, cfg.class_balance)
  idx = batch_indices(task, targets.y_train, cfg, seed)
  params, losses = _linear_train_fn(task, cfg)(jnp.asarray(ftr), jnp.asarray(targets.y_train),
                                               jnp.asarray(weights), jnp.asarray(idx))
  y_pred = targets.decode(task, LinearHead(task.out_dim).apply({"params": params}, jnp.asarray(fev)))
  losses = np.asarray(losses)
  # The same head on raw (unstandardised) features: W / sd, b - (mu / sd) W (LP-FT's start).
  w, b = np.asarray(params["linear"]["kernel"]), np.asarray(params["linear"]["bias"])
  raw_head = {"linear": {"kernel": (w / sd[:, None]).astype(np.float32),
                         "bias": (b - (mu / sd) @ w).astype(np.float32)}}
  return {"seed": seed, "y_pred": y_pred,
          "train_loss_first": float(losses[: max(1, len(losses) // 20)].mean()),
          "train_loss_last": float(losses[-max(1, len(losses) // 20):].mean()), "head": raw_head}


# --- finetuning -------------------------------------------------------------------------------


def _head(task: Task, cfg: ProbeConfig):
  return LinearHead(task.out_dim) if cfg.head == "lp" else MLPHead(task.out_dim)


@functools.lru_cache(maxsize=32)
def _finetune_step_fn(model: HTT, sensor: str, task: Task, cfg: ProbeConfig):
  head, tx = _head(task, cfg), _optimizer(cfg)

  def loss_fn(params, x, y, weights_K):
    pooled = pool_tokens(embed(model, params, sensor, x).astype(jnp.float32), cfg.pool)
    return task_loss(task, head.apply({"params": params["head"]}, pooled), y, weights_K)

  def step(params, opt_state, x, y, weights_K):
    loss, grads = jax.value_and_grad(loss_fn)(params, x, y, weights_K)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  return jax.jit(step, donate_argnums=(0, 1)), tx


def finetune(model: HTT, backbone_params: dict, data: TaskData, cfg: ProbeConfig, seed: int,
             log=None, head_params=None, predict_val: bool = False) -> dict:
  """Trains E_i + T + head from `backbone_params` ({'encoders', 'trunk'}; copied, not changed).

  head_params: the initial head (cfg.head == "lp": the linear probe's `head`); default fresh.
  predict_val: also predict the validation fold (`y_pred_val`, `val_metrics`).
  Returns metrics on the test fold, predictions, the loss curve and the trained parameters.
  """
  task, sensor = data.task, data.sensor
  t0 = time.perf_counter()
  targets = Targets.of(task, data.train.y)
  weights = jnp.asarray(class_weights(task, targets.y_train, cfg.class_balance))
  idx = batch_indices(task, targets.y_train, cfg, seed)
  head = _head(task, cfg)
  if head_params is None:
    if cfg.head == "lp":
      raise ValueError("finetune with head='lp' needs the linear probe's head_params (LP-FT)")
    head_params = head.init(jax.random.fold_in(jax.random.key(seed), 7),
                            pool_tokens(jnp.zeros((1, 1, model.config.dim), jnp.float32), cfg.pool))["params"]
  # Copies: the step donates its inputs, and the caller's backbone must stay as it was.
  params = jax.tree.map(jnp.array, {**sensor_params(backbone_params, sensor), "head": head_params})
  # The step does not depend on the augmentation: one compile serves both.
  step, tx = _finetune_step_fn(single_sensor_model(model, sensor), sensor, task,
                               dataclasses.replace(cfg, augment="none"))
  opt_state = tx.init(params)
  spec = model.spec(sensor)
  augmented = augments(task, spec, cfg)
  rng = np.random.default_rng([seed, 29])
  losses = []
  for k in range(cfg.steps):
    ids = idx[k]
    x = augment_batch(spec, data.train.x[ids], data.norm_stats, rng) if augmented else data.train.x[ids]
    params, opt_state, loss = step(params, opt_state, x, targets.y_train[ids], weights)
    losses.append(loss)
    if log is not None and (k + 1) % max(cfg.steps // 4, 1) == 0:
      log(f"    step {k + 1}/{cfg.steps} loss {float(loss):.4f}")
  losses = np.asarray(jax.device_get(losses), np.float32)
  if not np.all(np.isfinite(losses)):
    raise FloatingPointError(f"finetune {sensor}/{task.name} seed {seed}: non-finite loss at step "
                             f"{int(np.argmin(np.isfinite(losses)))}")
  def predict(x: np.ndarray) -> np.ndarray:
    pooled = pooled_features(model, params, sensor, x, cfg.eval_batch, cfg.pool)
    return targets.decode(task, head.apply({"params": params["head"]}, jnp.asarray(pooled)))

  y_pred = predict(data.test.x)
  val = {}
  if predict_val:
    if data.val is None:
      raise ValueError(f"finetune {sensor}/{task.name}: predict_val, but the split has no validation fold")
    y_val = predict(data.val.x)
    val = {"y_pred_val": y_val, "val_metrics": metrics_of(data, y_val, fold="val")}
  return {"seed": seed, "metrics": metrics_of(data, y_pred), "y_pred": y_pred, **val,
          "train_loss_first": float(losses[: max(1, len(losses) // 20)].mean()),
          "train_loss_last": float(losses[-max(1, len(losses) // 20):].mean()),
          "seconds": time.perf_counter() - t0, "augmented": augmented, "params": params}
