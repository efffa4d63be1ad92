"""The pretraining program: data -> sharded jitted step -> metrics, figures, checkpoints, export.

`train(config, workdir)` is everything `python -m experiments.pretrain` does. The resume order
is documented in `experiments.training.checkpointing`.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from pathlib import Path

import jax
import numpy as np

from experiments.runtime import allocator
from experiments.runtime.console import UsageError
from experiments.training import checkpointing, config_validation, figures, sharding
from experiments.training.metrics_writer import MetricsWriter, read_metrics
from experiments.training.model_summary import build_model
from htt_jax import backbone as backbone_lib
from htt_jax.pretraining import optimizer
from htt_jax.pretraining import train_step as ts


class NonFiniteError(FloatingPointError):
  pass


def log(msg: str) -> None:
  if jax.process_index() == 0:
    print(msg, flush=True)


def default_data_root(cfg) -> Path:
  return Path(cfg.data.cache_dir).expanduser() / f"hpt-sim-{cfg.data.preset}-seed{cfg.seed}"


def _cached_generator(root: Path) -> str | None:
  try:
    return json.loads((root / "manifest.json").read_text())["provenance"]["generator"]
  except (OSError, ValueError, KeyError, TypeError):
    return None


def resolve_data_root(cfg) -> Path:
  """config.data.root, or the simulated preset in the cache, (re)generated first if it is
  missing or was made by another simulator version."""
  if cfg.data.root:
    return Path(cfg.data.root).expanduser().resolve()
  root = default_data_root(cfg)
  if jax.process_index() == 0:
    from data_pipelines.sim import simulator  # only the default data needs the simulator
    found = _cached_generator(root)
    if found != simulator.SIM_VERSION:
      why = "one time" if found is None else f"the cached copy is from {found}"
      log(f"generating the simulated '{cfg.data.preset}' dataset into {root} ({why})")
      simulator.generate(root, preset=cfg.data.preset, seed=cfg.seed, progress=True, overwrite=True)
  _barrier("data")
  return root


def open_store(cfg, root: Path):
  from data_pipelines.store import hpt_store
  try:
    dataset = hpt_store.open_dataset(root)
  except Exception as e:  # any failure to open means: not a usable store
    raise UsageError(f"config.data.root={str(root)!r} is not an HPT store: {e}") from e
  missing = [s for s in cfg.sensors if s not in dataset.sensor_specs]
  if missing:
    raise UsageError(f"config.data.root={str(root)!r}: the store has no sensor(s) {missing}; "
                     f"it has {sorted(dataset.sensor_specs)}")
  return dataset


def pretrain_augment(cfg, dataset):
  """The pipeline's per-sample augmentation that `config.data.augment` names (None: "none"),
  turning the sensors of `config.data.augment_sensors` (empty: every pretrained sensor)."""
  if cfg.data.augment == "none":
    return None
  from data_pipelines import augment
  used = sorted(cfg.data.augment_sensors or {s for pair in cfg.pairs for s in pair})
  return augment.PairedDihedral({s: dataset.sensor_specs[s] for s in used},
                                {s: dataset.norm_stats[s] for s in used})


def _barrier(name: str) -> None:
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices(name)


class _StopFlag:
  """Ctrl-C / SIGTERM ask the loop to checkpoint and exit after the current step.

  `should_stop(boundary)` is the loop's one read of the flag per step. One process stops
  at the step where it reads the flag. Several processes must stop (and save: a collective) at
  the same step, so at each log/checkpoint boundary they exchange their flags and all stop if
  any was asked to: a signal to one process (or to each at different moments) stops them all.
  """

  def __init__(self):
    self.requested = False
    self._previous = {}

  def __enter__(self):
    for sig in (signal.SIGINT, signal.SIGTERM):
      self._previous[sig] = signal.signal(sig, self._handle)
    return self

  def _handle(self, signum, frame):
    if self.requested:  # second Ctrl-C: give up at once
      raise KeyboardInterrupt
    self.requested = True
    if jax.process_count() == 1:
      log(f"\n{signal.Signals(signum).name}: saving a checkpoint after this step, then exiting")
    else:  # said by the process that got it: the others learn it at the next log step
      print(f"\nprocess {jax.process_index()}: {signal.Signals(signum).name}: all processes save a "
            f"checkpoint at the next log or checkpoint step, then exit", flush=True)

  def __exit__(self, *exc):
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)

  def should_stop(self, boundary: bool) -> bool:
    """Whether to save and stop after this step; collective when there are several processes
    (every process calls it with the same `boundary`)."""
    if jax.process_count() == 1:
      return self.requested
    if not boundary:
      return False
    from jax.experimental import multihost_utils
    flags = multihost_utils.process_allgather(np.array([self.requested], dtype=np.int32))
    return bool(np.any(flags))


def _progress_line(step, total, rate, m) -> str:
  eta = (total - step) / rate if rate > 0 else math.inf
  mae = " ".join(f"{k[4:]}={v:.3f}" for k, v in m.items() if k.startswith("mae/"))
  align = " ".join(f"{k[6:]}={v:.3f}" for k, v in m.items() if k.startswith("align/"))
  return (f"step {step}/{total} | {rate:.2f} steps/s | ETA {eta / 60:.1f} min | mae {mae} | "
          f"align {align} | alpha {m['alpha']:.3f} lr {m['lr']:.2e} gnorm {m['grad_norm']:.2f}")


def build(cfg):
  """Model, optimizer, mesh, abstract state and its shardings, and the jitted functions."""
  model = build_model(cfg)
  tx = optimizer.make_optimizer(cfg.optim, cfg.total_steps)
  mesh = sharding.make_mesh(cfg.mesh)
  abstract = jax.eval_shape(lambda: ts.init_state(model, tx, jax.random.key(0)))
  state_sh = sharding.state_shardings(mesh, abstract)
  abstract = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, state_sh)
  batch_sh = {"+".join(p): {s: sharding.batch_sharding(mesh) for s in p} for p in model.pairs}
  init_fn = jax.jit(lambda key: ts.init_state(model, tx, key), out_shardings=state_sh)
  step_fn = jax.jit(ts.make_train_step(model, tx, cfg),
                    in_shardings=(state_sh, batch_sh, sharding.replicated(mesh)),
                    out_shardings=(state_sh, sharding.replicated(mesh)), donate_argnums=(0,))
  return model, tx, mesh, abstract, init_fn, step_fn


def restore_or_init(cfg, ckpt, abstract, init_fn, data_iter):
  """Resume order: own latest -> config.resume_from -> config.init_from (params) -> scratch."""
  if ckpt.latest_step() is not None:
    state, step = checkpointing.restore_full(ckpt.directory, abstract, data_iter, where="workdir")
    return state, f"resumed from this workdir's checkpoint at step {step}"
  if cfg.resume_from:
    directory = checkpointing.checkpoints_of(cfg.resume_from)
    state, step = checkpointing.restore_full(directory, abstract, data_iter, where="config.resume_from")
    return state, f"resumed from config.resume_from={directory} at step {step}"
  state = init_fn(jax.random.key(cfg.seed))
  if cfg.init_from:
    found, groups = checkpointing.restore_params(cfg.init_from, abstract.params, where="config.init_from")
    params = dict(state.params)
    params.update(jax.tree.map(lambda a, s: jax.device_put(a, s.sharding), found,
                               {k: abstract.params[k] for k in found}))
    state = state.replace(params=params, opt_state=jax.jit(lambda p: _tx_init(cfg, p))(params))
    return state, f"parameters {groups} from config.init_from={cfg.init_from}; fresh optimizer"
  return state, "initialised from scratch"


def _tx_init(cfg, params):
  return optimizer.make_optimizer(cfg.optim, cfg.total_steps).init(params)


def train(cfg, workdir, *, until: int | None = None) -> dict:
  """Runs (or resumes) pretraining in `workdir`; returns a small summary.

  until: stop at this step (checkpointed there) instead of `cfg.total_steps`, with the learning
    rate and alignment schedules still those of `cfg.total_steps`: a prefix of the run that
    other runs branch from (`config.resume_from`). The backbone is exported only at total_steps.
  """
  until = cfg.total_steps if until is None else until
  if not 0 < until <= cfg.total_steps:
    raise ValueError(f"until={until} must be in 1..total_steps={cfg.total_steps}")
  config_validation.validate(cfg, num_devices=jax.device_count(), process_count=jax.process_count())
  workdir = Path(workdir).expanduser().resolve()
  workdir.mkdir(parents=True, exist_ok=True)
  primary = jax.process_index() == 0
  if primary:
    (workdir / "config.json").write_text(cfg.to_json_best_effort(indent=1))
  root = resolve_data_root(cfg)
  dataset = open_store(cfg, root)
  model, tx, mesh, abstract, init_fn, step_fn = build(cfg)

  from data_pipelines import pipeline  # data flows in from upstream; nothing here reaches back
  data_iter = iter(pipeline.pretrain_dataset(
      root, pairs=cfg.pairs, batch_size=cfg.batch_size, image_size=cfg.model.image_size,
      seed=cfg.seed, process_index=jax.process_index(), process_count=jax.process_count(),
      worker_count=cfg.data.worker_count, augment=pretrain_augment(cfg, dataset),
      read_threads=cfg.data.read_threads, prefetch=max(cfg.data.prefetch, 1),
      cache_bytes=cfg.data.stream_cache_mib * 2**20))
  ckpt = checkpointing.Checkpointer(workdir, keep=cfg.keep_checkpoints)
  state, how = restore_or_init(cfg, ckpt, abstract, init_fn, data_iter)
  start = int(state.step)
  log(f"{how}; data {root}; mesh {dict(mesh.shape)}; {jax.device_count()} device(s), "
      f"{jax.process_count()} process(es); host allocator {allocator.loaded()}")
  meta = checkpointing.meta_json(cfg)
  writer = MetricsWriter(workdir, enabled=primary, resume_step=start)
  recon = (figures.TrainingReconstructions(model, abstract.params, sharding.replicated(mesh),
                                           settings=ts.MaeSettings.from_config(cfg))
           if cfg.figure_every and jax.process_count() == 1 else None)
  base_key = jax.random.key(cfg.seed)
  pending: list[tuple[int, dict]] = []
  last = {"step": start, "time": time.perf_counter()}
  summary = {"start_step": start, "resumed": how}

  def flush(step):
    fetched = jax.device_get(pending)
    pending.clear()
    for s, m in fetched:
      for k, v in m.items():
        if not np.isfinite(v):
          raise NonFiniteError(f"step {s}: metric {k!r} is {float(v)}; stopping (last good "
                               f"checkpoint: {ckpt.latest_step()})")
      writer.write(s, m)
    writer.flush()
    now = time.perf_counter()
    rate = (step - last["step"]) / max(now - last["time"], 1e-9)
    last.update(step=step, time=now)
    if fetched:
      summary["last_metrics"] = {k: float(v) for k, v in fetched[-1][1].items()}
      log(_progress_line(step, until, rate, summary["last_metrics"]))

  step = start
  with mesh, _StopFlag() as stop:
    try:
      while step < until:
        local_batch = next(data_iter)
        batch = sharding.global_batch(mesh, local_batch)
        state, metrics = step_fn(state, batch, base_key)
        step += 1
        pending.append((step, metrics))
        # Read the flag once per step: its handler runs whenever the main thread wakes up (often
        # right after the blocking flush below), and a stop must not skip the save it promises.
        scheduled = step % cfg.checkpoint_every == 0 or step == until
        stopping = stop.should_stop(scheduled or step % cfg.log_every == 0)
        save = scheduled or stopping
        if save or step % cfg.log_every == 0:
          flush(step)
        if save:
          ckpt.save(step, state, data_iter, meta)
        if recon is not None and step % cfg.figure_every == 0:
          recon.save(workdir / "figures" / f"reconstructions_{step:07d}.png", state.params,
                     ts.flatten_batch(model, local_batch), base_key, step)
        if stopping:
          break
    finally:
      ckpt.close()
      writer.close()
      if recon is not None:
        recon.close()
  summary["end_step"] = step
  if step >= cfg.total_steps:
    if primary:
      figures.save_loss_curves(workdir / "figures" / "loss_curves.png", read_metrics(workdir))
    if cfg.export_backbone:
      summary["backbone"] = str(export(workdir, model, state.params, dataset, cfg, step))
  log(json.dumps({k: v for k, v in summary.items() if k != "last_metrics"}))
  return summary


def export(workdir, model, params, dataset, cfg, step) -> Path:
  """Writes workdir/backbone (encoders + trunk, config, registry, normalisation stats)."""
  from jax.experimental import multihost_utils
  params = multihost_utils.process_allgather({k: params[k] for k in ("encoders", "trunk")}, tiled=True)
  path = backbone_lib.export_backbone(
      Path(workdir) / "backbone", model, params, {s: dataset.norm_stats[s] for s in cfg.sensors},
      provenance={"config": json.loads(cfg.to_json_best_effort()), "step": int(step),
                  "data": str(dataset.path)})
  log(f"exported the backbone to {path}")
  return path


def read_workdir_config(workdir):
  """The config a workdir was trained with (its config.json, with JSON's lists back as tuples).

  A key the workdir's config predates takes the paper config's value, which every such switch
  keeps equal to the behaviour before it existed (e.g. `mae_tube_masking`)."""
  import ml_collections

  from experiments.configs import htt_paper

  def merged(base: dict, saved: dict) -> dict:
    return {**base, **{k: merged(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict)
                       else v for k, v in saved.items()}}

  saved = json.loads((Path(workdir) / "config.json").read_text())
  cfg = ml_collections.ConfigDict(merged(htt_paper.get_config().to_dict(), saved))
  cfg.pairs = tuple(tuple(p) for p in cfg.pairs)
  cfg.mesh = tuple(tuple(a) for a in cfg.mesh)
  return cfg


def export_from_workdir(workdir) -> Path:
  """`python -m experiments.export`: the backbone of a workdir's latest checkpoint."""
  workdir = Path(workdir).expanduser().resolve()
  cfg = read_workdir_config(workdir)
  model, tx, mesh, abstract, init_fn, step_fn = build(cfg)
  found, _ = checkpointing.restore_params(workdir, abstract.params, where=str(workdir))
  dataset = open_store(cfg, resolve_data_root(cfg))
  step = checkpointing.Checkpointer(workdir, keep=cfg.keep_checkpoints).latest_step()
  return export(workdir, model, found, dataset, cfg, step)


if __name__ == "__main__":
  sys.exit("run: python -m experiments.pretrain --config experiments/configs/htt_cpu.py")
