"""New sensors for a pretrained backbone (paper Q5): zero-shot reuse of an encoder, or adaptation.

  zero-shot:  the new sensor borrows an existing sensor's encoder unchanged (the paper applies
              the 9DTact encoder to the unseen Sharpa finger-tip and the GelSight Mini encoder to
              ManiFeel's tactile RGB). Needs the same family and patching.
  adaptation: a new encoder E_new and decoder D_new are trained with the MAE loss (eq. 1) on
              the new sensor's unlabelled windows, through the FROZEN pretrained trunk T
              (ManiFeel's TacFF encoder: "initializing new encoder and decoder with pretrained
              shared [trunk] ... train with MAE loss"). Only E_new and D_new receive updates;
              the exported trunk is the loaded arrays themselves, bit for bit.
Both write an ordinary backbone directory (encoders incl. the new one, the trunk, and the new
sensor's normalisation statistics) that `experiments.probe` and `htt_jax.encode` load.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from experiments.runtime import files
from experiments.training import figures
from htt_jax.backbone import Backbone, export_backbone, load_backbone
from htt_jax.model.htt import HTT
from htt_jax.pretraining import optimizer
from htt_jax.pretraining.train_step import mae_losses


def _compatible(src, dst) -> bool:
  """Same token layout: an encoder of `src` can read `dst` windows."""
  return (src.family == dst.family and src.patch_dim() == dst.patch_dim()
          and src.frames_per_window == dst.frames_per_window and src.patch_time == dst.patch_time
          and src.patch_size == dst.patch_size)


def with_sensor(model: HTT, spec) -> HTT:
  """The backbone's model with one more sensor (same architecture and pairs). Adaptation trains
  an encoder and a decoder only, so the model has no summary heads (`ModelConfig.summary_heads`)
  whatever the pretraining run had."""
  if spec.name in [s.name for s in model.specs]:
    raise ValueError(f"the backbone already has sensor {spec.name!r}")
  config = dataclasses.replace(model.config, summary_heads=False, summary_texture="none")
  return HTT(config, model.specs + (spec,), model.pairs)


def store_sensor(data_dir, sensor: str):
  """(spec, (mean, std)) of `sensor` as recorded in an HPT store."""
  from data_pipelines.store import hpt_store
  store = hpt_store.open_dataset(data_dir)
  if sensor not in store.sensor_specs:
    raise KeyError(f"{store.path / 'manifest.json'}: no sensor {sensor!r}; the store has "
                   f"{store.sensor_names}")
  return store.sensor_specs[sensor], store.norm_stats[sensor]


def zero_shot(backbone: Backbone, spec, via: str, norm_stats=None) -> Backbone:
  """A backbone in which `spec.name` uses the encoder of sensor `via` unchanged.

  norm_stats: (mean, std) for the new sensor; default `via`'s (no data of the new sensor used).
  """
  if via not in backbone.params["encoders"]:
    raise KeyError(f"zero-shot source {via!r} is not in the backbone; it has "
                   f"{sorted(backbone.params['encoders'])}")
  src = backbone.model.spec(via)
  if not _compatible(src, spec):
    raise ValueError(f"sensor {spec.name!r} ({spec.family}, patch_dim {spec.patch_dim()}) cannot use "
                     f"the encoder of {via!r} ({src.family}, patch_dim {src.patch_dim()})")
  model = with_sensor(backbone.model, spec)
  encoders = {**backbone.params["encoders"], spec.name: backbone.params["encoders"][via]}
  stats = {**backbone.norm_stats, spec.name: norm_stats if norm_stats is not None
           else backbone.norm_stats[via]}
  info = {**backbone.info, "zero_shot": {"sensor": spec.name, "encoder_of": via,
                                         "norm_stats": "given" if norm_stats is not None else via}}
  return Backbone(model=model, params={"encoders": encoders, "trunk": backbone.params["trunk"]},
                  norm_stats=stats, info=info)


@dataclasses.dataclass(frozen=True)
class AdaptConfig:
  """steps x batch_size windows of the new sensor; AdamW (paper's betas and decay), warm-up +
  cosine; init_encoder_from: start E_new from an existing compatible encoder (default: random,
  as the paper)."""

  steps: int = 400
  batch_size: int = 32
  lr: float = 5e-4
  warmup_steps: int = 40
  weight_decay: float = 0.05
  seed: int = 0
  split: str = "pretrain"
  init_encoder_from: str | None = None
  log_every: int = 50


def init_new_sensor(model: HTT, sensor: str, key):
  """Fresh (encoder, decoder) params of `sensor` (jit it: one compile instead of many ops)."""
  spec = model.spec(sensor)
  one = jnp.zeros((1, 1), jnp.int32)
  encoder = model.encoder_module(sensor).init(
      jax.random.fold_in(key, 0), jnp.zeros((1, 1, spec.patch_dim()), jnp.float32), one)["params"]
  decoder = model.decoder_module(sensor).init(
      jax.random.fold_in(key, 1), jnp.zeros((1, 1, model.config.dim)), one, one)["params"]
  return encoder, decoder


def _optim_config(cfg: AdaptConfig) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(dict(
      peak_lr=cfg.lr, init_lr=cfg.lr / 100, end_lr=cfg.lr / 100, warmup_steps=cfg.warmup_steps,
      clip_norm=1.0, weight_decay=cfg.weight_decay, b1=0.9, b2=0.95))


def _adapt_step(model: HTT, sensor: str, tx):
  def loss_fn(trainable, trunk, x, rng):
    params = {"encoders": {sensor: trainable["encoder"]}, "decoders": {sensor: trainable["decoder"]},
              "trunk": trunk}
    return mae_losses(model, params, {sensor: x}, rng)[sensor]

  def step(trainable, opt_state, trunk, x, rng):
    # Gradients w.r.t. E_new and D_new only: T is an input, never updated (it is only read).
    loss, grads = jax.value_and_grad(loss_fn)(trainable, trunk, x, rng)
    updates, opt_state = tx.update(grads, opt_state, trainable)
    return optax.apply_updates(trainable, updates), opt_state, loss

  return jax.jit(step, donate_argnums=(0, 1))


def adapt(backbone: Backbone, data_dir, sensor: str, cfg: AdaptConfig, log=print):
  """Trains E_new + D_new for `sensor` against the frozen trunk; returns (backbone, summary)."""
  from data_pipelines import pipeline

  spec, stats = store_sensor(data_dir, sensor)
  model = with_sensor(backbone.model, spec)
  key = jax.random.key(cfg.seed)
  encoder, decoder = jax.jit(functools.partial(init_new_sensor, model, sensor))(key)
  if cfg.init_encoder_from:
    src = backbone.model.spec(cfg.init_encoder_from)
    if not _compatible(src, spec):
      raise ValueError(f"init_encoder_from={cfg.init_encoder_from!r} is not compatible with {sensor!r}")
    encoder = backbone.params["encoders"][cfg.init_encoder_from]
  trainable = jax.tree.map(jnp.array, {"encoder": encoder, "decoder": decoder})
  tx = optimizer.make_optimizer(_optim_config(cfg), cfg.steps)
  opt_state = tx.init(trainable)
  trunk = jax.tree.map(jnp.asarray, backbone.params["trunk"])
  step = _adapt_step(model, sensor, tx)
  data = iter(pipeline.task_dataset(data_dir, split=cfg.split, fold=None, sensor=sensor,
                                    batch_size=cfg.batch_size, image_size=model.config.image_size,
                                    seed=cfg.seed, shuffle=True, repeat=True))
  log(f"adapting a new {spec.family} encoder for {sensor!r} against the frozen trunk: "
      f"{cfg.steps} steps x {cfg.batch_size} windows of split {cfg.split!r}")
  t0 = time.perf_counter()
  curve = []
  last_x = None
  for k in range(cfg.steps):
    last_x = next(data)["x"]
    trainable, opt_state, loss = step(trainable, opt_state, trunk, last_x, jax.random.fold_in(key, 100 + k))
    if (k + 1) % cfg.log_every == 0 or k + 1 == cfg.steps:
      loss = float(loss)
      if not np.isfinite(loss):
        raise FloatingPointError(f"adapting {sensor!r}: MAE loss is {loss} at step {k + 1}")
      curve.append({"step": k + 1, "mae": loss})
      log(f"  step {k + 1}/{cfg.steps} mae {loss:.4f} ({(k + 1) / (time.perf_counter() - t0):.2f} steps/s)")
  params = {"encoders": {**backbone.params["encoders"], sensor: jax.device_get(trainable["encoder"])},
            "trunk": backbone.params["trunk"]}  # the loaded arrays: unchanged by construction
  info = {**backbone.info, "adapted": {"sensor": sensor, "config": dataclasses.asdict(cfg),
                                       "curve": curve, "data": str(data_dir),
                                       "seconds": round(time.perf_counter() - t0, 1)}}
  adapted = Backbone(model=model, params=params, norm_stats={**backbone.norm_stats, sensor: stats},
                     info=info)
  recon = figures.reconstruct_fn(model)(
      {"encoders": {sensor: trainable["encoder"]}, "decoders": {sensor: trainable["decoder"]},
       "trunk": trunk}, {sensor: last_x[:2]}, jax.random.key(1))[sensor]
  return adapted, {"curve": curve, "reconstruction": jax.device_get(recon)}


def export(backbone: Backbone, out_dir, provenance_extra: dict) -> Path:
  """Writes a backbone directory for `backbone` (encoders + trunk + stats)."""
  prov = {**backbone.info.get("provenance", {}), **provenance_extra}
  return export_backbone(out_dir, backbone.model, backbone.params, backbone.norm_stats, prov)


def run_adapt(backbone_dir, sensor: str, data_dir, out_dir, cfg: AdaptConfig | None = None, *,
              zero_shot_from: str | None = None, zero_shot_norm: str = "source", log=print) -> Path:
  """`python -m experiments.adapt`: writes OUT (a backbone dir) and OUT/adaptation/ (curve, figure)."""
  base = load_backbone(backbone_dir)
  out_dir = Path(out_dir)
  if zero_shot_from:
    spec, stats = store_sensor(data_dir, sensor)
    if zero_shot_norm not in ("source", "target"):
      raise ValueError(f"zero_shot_norm must be 'source' or 'target', got {zero_shot_norm!r}")
    new = zero_shot(base, spec, zero_shot_from, stats if zero_shot_norm == "target" else None)
    path = export(new, out_dir, {"zero_shot": new.info["zero_shot"], "base": str(backbone_dir)})
    log(f"zero-shot backbone for {sensor!r} (encoder of {zero_shot_from!r}) written to {path}")
    return path
  cfg = cfg or AdaptConfig()
  new, summary = adapt(base, data_dir, sensor, cfg, log=log)
  path = export(new, out_dir, {"adapted": new.info["adapted"], "base": str(backbone_dir)})
  figures.save_reconstructions(out_dir / "adaptation" / "reconstructions.png", new.model,
                               {sensor: summary["reconstruction"]}, cfg.steps)
  files.write_json_atomic(out_dir / "adaptation" / "metrics.json",
                                 {"sensor": sensor, "curve": summary["curve"],
                                  "config": dataclasses.asdict(cfg), "base": str(backbone_dir)})
  log(f"adapted backbone for {sensor!r} written to {path}; curve {json.dumps(summary['curve'][-1])}")
  return path
