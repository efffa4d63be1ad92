"""Downstream probes (DESIGN §9): one backbone (or Scratch), one task, one sensor, several seeds.

    python -m experiments.probe --backbone runs/htt/backbone --data DATA --task slip \
        --sensor xela --mode finetune --seeds 3 --out results/probe_xela_slip

Methods:
  a pretrained backbone (MAE or HTT): its E_i and T, probed `linear` (frozen) or `finetune`.
  scratch: the same E_i + T architecture, randomly initialised for every seed and made
    sensor-specific (the trunk's blocks become the sensor's own extra layers: the paper's
    "same per-modality encoder architectures ... with more layers", appendix B). Finetuned it is
    the paper's Scratch baseline; probed `linear` it is the random-weights control.
Results: result.json (config, per-seed metrics, mean ± std), result.md, and pictures.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from experiments.evaluation.probe import metrics as probe_metrics
from experiments.evaluation.probe import report as probe_report
from experiments.evaluation.probe.data import TaskData, load_task
from experiments.evaluation.probe.train import (
  ProbeConfig,
  default_config,
  finetune,
  finetune_candidates,
  pooled_features,
  train_linear,
)
from experiments.runtime import files
from htt_jax.backbone import Backbone, load_backbone
from htt_jax.model.htt import HTT, ModelConfig

SCRATCH = "scratch"


def scratch_model(config: ModelConfig, spec) -> HTT:
  """A one-sensor HTT (E_i + T, no heads) of the given architecture."""
  return HTT(config, (spec,), ())


@functools.lru_cache(maxsize=16)
def _init_fn(model: HTT):
  return jax.jit(lambda key: model.init(key, with_heads=False))


def scratch_params(model: HTT, seed: int) -> dict:
  """Random E_i + T for one seed (the same init as pretraining uses)."""
  return _init_fn(model)(jax.random.fold_in(jax.random.key(seed), 1))


@dataclasses.dataclass
class Method:
  """What is probed: a name for tables, the model, and params per seed (fixed or random); or,
  for a raw-signal baseline, no model and `features(data, fold) -> [n, F]` (linear probes only)."""

  name: str
  model: HTT | None
  params_for_seed: Callable[[int], dict] | None
  norm_stats: tuple | None  # inputs are normalised with these (None: the store's)
  source: str  # backbone directory, "scratch" or "raw"
  fixed: bool  # the same params for every seed (a pretrained backbone)
  features: Callable[[TaskData, str], np.ndarray] | None = None


def backbone_method(backbone: Backbone, sensor: str, name: str, source: str = "") -> Method:
  if sensor not in backbone.params["encoders"]:
    raise KeyError(f"backbone {source or name!r} has no encoder for sensor {sensor!r}; it has "
                   f"{sorted(backbone.params['encoders'])}. For a new sensor use "
                   f"`python -m experiments.adapt` (adaptation or --zero_shot_from).")
  if sensor not in backbone.norm_stats:
    raise KeyError(f"backbone {source or name!r} has no normalisation statistics for {sensor!r}")
  params = backbone.params
  return Method(name, backbone.model, lambda seed: params, backbone.norm_stats[sensor],
                source or name, fixed=True)


def raw_method(name: str = "Raw") -> Method:
  """The raw-signal baseline: `experiments.evaluation.raw_features.stored_features` (pose-invariant
  statistics of the stored windows, the features of `benchmarks.sim_learnability`)."""
  from data_pipelines.store import hpt_store
  from experiments.evaluation import raw_features

  stores = functools.lru_cache(maxsize=2)(hpt_store.open_dataset)  # opened once, not per fold

  def features(data: TaskData, fold: str) -> np.ndarray:
    return raw_features.stored_features(stores(data.data_dir), data.sensor, getattr(data, fold).window_ids)

  return Method(name, None, None, None, "raw", fixed=True, features=features)


def scratch_method(config: ModelConfig, spec, name: str = "Scratch") -> Method:
  model = scratch_model(config, spec)
  return Method(name, model, lambda seed: scratch_params(model, seed), None, SCRATCH, fixed=False)


def probe(method: Method, data: TaskData, cfg: ProbeConfig, seeds, log=print,
          lp_config: ProbeConfig | None = None) -> tuple[dict, list]:
  """Runs `method` on `data` for every seed; returns (result dict, per-seed predictions).

  lp_config: the linear probe that initialises an LP-FT head (cfg.head == "lp"); default
  `default_config("linear")` with cfg's class balance.
  With finetuning grids (`ProbeConfig.augment_grid`, `lr_grid`) and a validation fold, the first
  seed finetunes every candidate and the one with the best validation metric is what every seed
  runs; the result's `selection` lists each candidate's validation (and, for reading only, test)
  metric.
  """
  task, sensor = data.task, data.sensor
  per_seed, preds = [], []
  t0 = time.perf_counter()
  feats = None
  if cfg.mode == "finetune" and cfg.head == "lp" and lp_config is None:
    lp_config = default_config("linear", class_balance=cfg.class_balance)
  if method.features is not None and cfg.mode != "linear":
    raise ValueError(f"{method.name}: raw-signal features take linear probes only, not {cfg.mode!r}")
  headline = probe_metrics.HEADLINE[task.name][0]
  run_cfg = dataclasses.replace(cfg, augment_grid=(), lr_grid=())  # what runs unless selected
  candidates = (finetune_candidates(task, method.model.spec(sensor), cfg)
                if cfg.mode == "finetune" and data.val is not None else [run_cfg])
  selection = None
  for seed in seeds:
    params = method.params_for_seed(seed) if method.params_for_seed is not None else None
    linear_cfg = cfg if cfg.mode == "linear" else lp_config if cfg.head == "lp" else None
    if linear_cfg is not None and (feats is None or not method.fixed):
      folds = {"train": data.train, "test": data.test}
      if linear_cfg.weight_decay_grid and data.val is not None:
        folds["val"] = data.val
      feats = {k: (method.features(data, k) if method.features is not None else
                   pooled_features(method.model, params, sensor, f.x, cfg.eval_batch, cfg.pool))
               for k, f in folds.items()}
    if linear_cfg is not None:
      run = train_linear(data, feats["train"], feats["test"], linear_cfg, seed,
                         feats_val=feats.get("val"))
    if cfg.mode == "finetune":
      head = run["head"] if cfg.head == "lp" else None
      if selection is None and len(candidates) > 1:
        run_cfg, run, selection = _select_finetune(method, params, data, candidates, seed, head, log)
      else:
        run = finetune(method.model, params, data, run_cfg, seed, log=None, head_params=head)
    m = run["metrics"]
    preds.append(run["y_pred"])
    chosen = ({"weight_decay": run["weight_decay"]} if cfg.mode == "linear"
              else {"augmented": run["augmented"], "lr": run_cfg.lr})
    per_seed.append({"seed": seed, **m, **chosen, "train_loss_first": run["train_loss_first"],
                     "train_loss_last": run["train_loss_last"], "seconds": round(run["seconds"], 2)})
    if log:
      how = "by val" if "val_metric" in run or selection is not None else "fixed"
      wd = (f", weight decay {run['weight_decay']:g} {how}" if cfg.mode == "linear"
            else f", lr {run_cfg.lr:g}{', augmented' if run['augmented'] else ''} {how}")
      log(f"  {method.name:>10s} {cfg.mode:8s} {sensor:8s} {task.name:14s} seed {seed}: "
          f"{headline} {m[headline]:.3f}  (loss {run['train_loss_first']:.3f} -> "
          f"{run['train_loss_last']:.3f}{wd}, {run['seconds']:.1f} s)")
  summary = probe_metrics.summarize([{k: v for k, v in r.items()
                                      if k not in ("seconds", "weight_decay", "augmented", "lr")}
                                     for r in per_seed])
  result = {
      "method": method.name, "backbone": method.source, "task": task.name, "sensor": sensor,
      "mode": cfg.mode, "seeds": list(seeds), "config": dataclasses.asdict(cfg),
      "model": dataclasses.asdict(method.model.config) if method.model is not None else None,
      "data": {"dir": data.data_dir, "train_windows": len(data.train), "test_windows": len(data.test),
               "val_windows": len(data.val) if data.val is not None else 0,
               "class_names": list(data.class_names),
               "train_class_counts": (np.bincount(data.train.y, minlength=data.task.out_dim).tolist()
                                      if task.kind == "classify" else None)},
      "per_seed": per_seed, "summary": summary, "selection": selection,
      "seconds": round(time.perf_counter() - t0, 1),
  }
  return result, preds


def _select_finetune(method: Method, params, data: TaskData, candidates: list[ProbeConfig], seed: int,
                     head, log=None) -> tuple[ProbeConfig, dict, dict]:
  """Finetunes every candidate for `seed`; returns the best on the validation fold, its run, and
  the record of the choice."""
  headline = probe_metrics.HEADLINE[data.task.name][0]
  runs = []
  for c in candidates:
    runs.append(finetune(method.model, params, data, c, seed, head_params=head, predict_val=True))
    if log:
      log(f"  {method.name:>10s} candidate augment {c.augment}, lr {c.lr:g}: validation {headline} "
          f"{runs[-1]['val_metrics'][headline]:.3f} ({runs[-1]['seconds']:.1f} s)")
  best = probe_metrics.best_index(data.task.name, [r["val_metrics"][headline] for r in runs])
  seconds = sum(r["seconds"] for r in runs)
  record = {"seed": seed, "metric": headline, "seconds": round(seconds, 2),
            "chosen": {"augment": candidates[best].augment, "lr": candidates[best].lr},
            "candidates": [{"augment": c.augment, "augmented": r["augmented"], "lr": c.lr,
                            "val": r["val_metrics"][headline], "test": r["metrics"][headline]}
                           for c, r in zip(candidates, runs)]}
  return candidates[best], {**runs[best], "seconds": seconds}, record


def write_result(out_dir, result: dict, data: TaskData, preds: list) -> Path:
  """result.json, result.md and the pictures of the first seed into out_dir."""
  out_dir = Path(out_dir)
  result = dict(result)
  result["pictures"] = probe_report.save_pictures(out_dir, result, data.test.y, preds[0],
                                                  data.class_names)
  files.write_json_atomic(out_dir / "result.json", result)
  files.write_text_atomic(out_dir / "result.md", probe_report.markdown(result))
  return out_dir / "result.json"


def model_config_from_file(path: str) -> ModelConfig:
  """The `model` section of an ml_collections config file (e.g. experiments/configs/htt_cpu.py)."""
  from experiments import configs

  return ModelConfig.from_config(configs.load_file(path).model)


def protocol_config(protocol: str | None, mode: str, task: str, optical: bool, **given) -> ProbeConfig:
  """The probe settings of `experiments.reproduce --scale protocol` for this mode, task and
  sensor family (None: `default_config`), with the `given` values (None: unset) in their place."""
  given = {k: v for k, v in given.items() if v is not None}
  if protocol is None:
    return default_config(mode, **given)
  from experiments.evaluation.reproduce.run import SCALES  # reproduce imports this module

  return dataclasses.replace(SCALES[protocol].probe_config(mode, optical, task), **given)


def run_probe(backbone: str, data_dir, task: str, sensor: str, mode: str, seeds, out_dir, *,
              cfg: ProbeConfig, scratch_config: str = "experiments/configs/htt_cpu.py",
              method_name: str | None = None, log=print) -> dict:
  """`python -m experiments.probe`: probe a backbone directory or "scratch"; writes out_dir."""
  from data_pipelines.store import hpt_store

  log = log or (lambda *a: None)
  store = hpt_store.open_dataset(data_dir)
  if sensor not in store.sensor_specs:
    raise KeyError(f"{store.path / 'manifest.json'}: no sensor {sensor!r}; the store has "
                   f"{store.sensor_names}")
  if backbone == SCRATCH:
    method = scratch_method(model_config_from_file(scratch_config), store.sensor_specs[sensor],
                            method_name or "Scratch")
  else:
    method = backbone_method(load_backbone(backbone), sensor, method_name or Path(backbone).name,
                             source=str(Path(backbone).resolve()))
  log(f"loading {task} windows of {sensor} from {store.path}")
  data = load_task(data_dir, task, sensor, image_size=method.model.config.image_size,
                   norm_stats=method.norm_stats)
  log(f"  {len(data.train)} train / {len(data.test)} test windows")
  result, preds = probe(method, data, cfg, seeds, log=log)
  write_result(out_dir, result, data, preds)
  log(probe_report.markdown(result))
  return result
