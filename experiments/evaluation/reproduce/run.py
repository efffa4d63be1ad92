"""The paper's evaluation (§5 and appendix tables) from one command, at CPU or paper scale.

    python -m experiments.reproduce --data DATA --out OUT --scale cpu

  1. pretrains two backbones with `experiments.training.trainer.train`: "MAE (ours)" (alpha = 0) and HTT,
     the alpha = 0 steps they share run once (`Scale.shared_prefix`);
  2. probes Scratch, MAE and HTT on every sensor x task (classification, force, slip), finetuned
     (the paper's protocol: Tables 1, 2, A1, A2) and linear on frozen features (with the
     random-weights control), several seeds each;
  3. new sensor (Q5): the held-out `gelsight` through the gsmini encoder (zero-shot) and through
     a new encoder adapted against HTT's frozen trunk, against Scratch;
  4. writes OUT/tables.md (the tables' analogues), OUT/claims.md (each claim of the paper checked
     on this data), OUT/results.json, and per-run result.json / result.md / pictures.
Every finished piece is kept (backbones, probe results): rerunning the command resumes.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from experiments.evaluation.adapt import AdaptConfig
from experiments.evaluation.probe.train import LINEAR_WEIGHT_DECAYS, ProbeConfig
from experiments.runtime import files

SENSORS = ("xela", "tac02", "dtact9", "gsmini")  # the paper's column order
TASKS = ("classification", "force", "slip")
METHODS = ("Scratch", "MAE", "HTT")


@dataclasses.dataclass(frozen=True)
class Scale:
  """How much compute each part gets.

  Attributes:
    pretrain_config: config file for both backbones (MAE sets align_weight_max = 0).
    pretrain_overrides: extra config overrides (dotted keys) for both backbones.
    htt_overrides: overrides for the HTT backbone alone (after pretrain_overrides); MAE, at
      alpha = 0 throughout, has no schedule to change.
    shared_prefix: HTT's first `align_hold_steps` steps (alpha = 0) are MAE's too, so they run
      once (OUT/pretrain/prefix) and both backbones continue from its checkpoint there
      (`config.resume_from`); MAE is still alpha = 0 throughout and HTT its own schedule.
    finetune_seeds, linear_seeds: seeds per probe.
    finetune, linear: probe optimisation.
    finetune_optical: finetuning of optical sensors if it differs (their steps cost ~6x a
      taxel step on a CPU); every method of a sensor gets the same budget.
    task_steps: ((task, taxel steps, optical steps), ...): a task finetuned for other step
      counts than `finetune` / `finetune_optical` say (warm-up kept at the same fraction).
    task_lr: ((task, taxel lr, optical lr), ...): a task finetuned at other peak learning rates.
    adapt: adaptation of the unseen sensor's encoder.
    unseen_sensor, zero_shot_from: the held-out sensor and the encoder it borrows zero-shot.
    unseen_episodes_per_object: its simulated classification grasps per object (None: preset's).
  """

  name: str
  pretrain_config: str
  pretrain_overrides: tuple = ()
  htt_overrides: tuple = ()
  shared_prefix: bool = False
  finetune_seeds: int = 3
  linear_seeds: int = 3
  finetune: ProbeConfig = ProbeConfig()
  linear: ProbeConfig = ProbeConfig(mode="linear", steps=1000, batch_size=256, lr=3e-3,
                                    warmup_steps=50, weight_decay_grid=LINEAR_WEIGHT_DECAYS,
                                    clip_norm=0.0)
  finetune_optical: ProbeConfig | None = None
  adapt: AdaptConfig = AdaptConfig()
  unseen_sensor: str = "gelsight"
  zero_shot_from: str = "gsmini"
  unseen_episodes_per_object: int | None = None
  unseen_finetune_tasks: tuple = TASKS
  task_steps: tuple = ()
  task_lr: tuple = ()

  def probe_config(self, mode: str, optical: bool, task: str | None = None) -> ProbeConfig:
    if mode == "linear":
      return self.linear
    cfg = self.finetune_optical if optical and self.finetune_optical is not None else self.finetune
    steps = _for_task(self.task_steps, task, optical)
    if steps is not None:
      cfg = dataclasses.replace(cfg, steps=steps, warmup_steps=round(cfg.warmup_steps * steps / cfg.steps))
    lr = _for_task(self.task_lr, task, optical)
    if lr is not None:
      cfg = dataclasses.replace(cfg, lr=lr)
    return cfg


def _for_task(entries, task: str | None, optical: bool):
  """The taxel or optical value of `task`'s entry in ((task, taxel, optical), ...); None if none."""
  for name, taxel, optical_value in entries:
    if name == task:
      return optical_value if optical else taxel
  return None


# CPU budget (2 idle cores, 90 minutes; the last run's phases are in BUILD_NOTES, "Downstream"):
# pretraining is htt_cpu's own run (the README's main job): 1,300 MAE-only steps, then alignment
# ramped in over the last 200 with the learning rate restarted to 3e-4 (E10: alignment from step
# 50 read out as late alignment did, at 2.6x the step's cost; E33: the restart). MAE and HTT
# share those 1,300 alpha = 0 steps (`shared_prefix`), which run once; each then continues for
# its last 200 steps under the same learning rate, so both pretrain for about the cost of
# one job (session 14, at 64 px and with alignment from step 50 for HTT, spent 28 of its 56
# minutes pretraining two separate runs). Finetuning is the other expensive part: an optical step
# of 16 windows costs ~6x a taxel one (72 tokens each at 96 px). So force and slip are finetuned
# for 3 seeds x 80 steps x 16 windows on optical sensors and 3 x 200 x 16 on taxel ones (issue
# 18 asks for 3 seeds; 2 until session 26), and classification, where
# steps paid most (issue 18: 1,000 augmented steps gave Scratch 1.6-2.7x the 80-200-step top-1),
# for 480 and 1,200 (E40, 3 seeds, against 240 and 600 until session 27: the pretrained backbone's
# top-1 +1.6 Xela, +0.1 TAC-02, +10.5 9DTact, +4.3 GSMini points; taxel 2,400 steps no better).
# So few steps cannot train an MLP head from zero, so the CPU scale finetunes LP-FT style: the
# head is the seed's linear probe (on the backbone's features, random ones for Scratch), then
# E_i + T + head train jointly. The linear probes on cached features are cheap
# and get 3 seeds. The unseen sensor is finetuned on classification only (linear probes on all
# three tasks). Classification and slip windows are finetuned under random flips and quarter
# turns (`augment="dihedral"`, taxel grids with their vectors): at 1,000 steps +9.5 points for
# Scratch and +14.7 for a pretrained backbone on 9DTact, +4.6 for Scratch on Xela (BUILD_NOTES,
# issue 18).
# Force is finetuned at lr 1e-3 on every sensor (E29, 3 seeds: every method's 3-D MAE is 0.1-0.3 N
# lower than at 3e-4 taxel / 1e-4 optical on all four sensors; E31: selecting between 1e-3 and
# 3e-3 on the validation fold picks 1e-3 for every method and sensor).
SCALES = {
    "cpu": Scale(
        name="cpu", pretrain_config="experiments/configs/htt_cpu.py",
        shared_prefix=True, finetune_seeds=3, linear_seeds=3,
        finetune=ProbeConfig(mode="finetune", steps=200, batch_size=16, lr=3e-4, warmup_steps=20,
                             weight_decay=0.05, clip_norm=1.0, head="lp", augment="dihedral"),
        finetune_optical=ProbeConfig(mode="finetune", steps=80, batch_size=16, lr=1e-4,
                                     warmup_steps=8, weight_decay=0.05, clip_norm=1.0, head="lp",
                                     augment="dihedral"),
        unseen_finetune_tasks=("classification",),
        task_steps=(("classification", 1200, 480),),
        task_lr=(("force", 1e-3, 1e-3),),
        adapt=AdaptConfig(steps=300, batch_size=32, lr=5e-4, warmup_steps=30),
        unseen_episodes_per_object=None),
    # Smoke test of the whole machinery in minutes (numbers mean nothing).
    "tiny": Scale(
        name="tiny", unseen_finetune_tasks=("classification",), pretrain_config="experiments/configs/htt_tiny.py",
        pretrain_overrides=(("total_steps", 10), ("checkpoint_every", 10), ("log_every", 5),
                            ("align_hold_steps", 5), ("align_ramp_steps", 3)),
        shared_prefix=True,
        finetune_seeds=2, linear_seeds=2,
        finetune=ProbeConfig(mode="finetune", steps=5, batch_size=8, lr=1e-3, warmup_steps=1,
                             head="lp", augment="dihedral"),
        linear=ProbeConfig(mode="linear", steps=20, batch_size=64, lr=3e-3, warmup_steps=2,
                           weight_decay_grid=(1e-4, 1.0), clip_norm=0.0),
        adapt=AdaptConfig(steps=5, batch_size=8, warmup_steps=1, log_every=5),
        unseen_episodes_per_object=2),
    "paper": Scale(
        name="paper", pretrain_config="experiments/configs/htt_paper.py",
        finetune_seeds=3, linear_seeds=3,
        finetune=ProbeConfig(mode="finetune", steps=3000, batch_size=64, lr=1e-4, warmup_steps=300,
                             weight_decay=0.05, clip_norm=1.0, eval_batch=256, augment="dihedral"),
        linear=ProbeConfig(mode="linear", steps=3000, batch_size=512, lr=3e-3, warmup_steps=100,
                           weight_decay_grid=LINEAR_WEIGHT_DECAYS, clip_norm=0.0, eval_batch=256),
        adapt=AdaptConfig(steps=5000, batch_size=128, lr=3e-4, warmup_steps=500)),
}


class Clock:
  """Wall time per phase, for the report."""

  def __init__(self):
    self.t0 = time.perf_counter()
    self.phases: dict[str, float] = {}

  def phase(self, name: str, seconds: float) -> None:
    self.phases[name] = round(self.phases.get(name, 0.0) + seconds, 1)

  def elapsed(self) -> float:
    return time.perf_counter() - self.t0


def load_config(path: str, data_dir, overrides=()):
  """A config file (`experiments.configs.load_file`) on the store `data_dir`, with overrides."""
  from experiments import configs

  cfg = configs.load_file(path)
  cfg.data.root = str(Path(data_dir).resolve())
  for key, value in overrides:
    node = cfg
    *parents, leaf = key.split(".")
    for p in parents:
      node = node[p]
    node[leaf] = value
  return cfg


def pretrain_configs(scale: Scale, data_dir) -> dict:
  """{"MAE": config, "HTT": config}: the scale's pretraining config for each backbone."""
  common = tuple(scale.pretrain_overrides)
  return {"MAE": load_config(scale.pretrain_config, data_dir, common + (("align_weight_max", 0.0),)),
          "HTT": load_config(scale.pretrain_config, data_dir, common + tuple(scale.htt_overrides))}


ALIGN_KEYS = ("align_weight_max", "align_hold_steps", "align_ramp_steps")


def shared_prefix_steps(configs: dict) -> int:
  """Steps MAE and HTT share: HTT's alpha = 0 hold, when the two configs differ in the
  alignment keys alone and MAE's alpha is 0 (0 otherwise: nothing to share)."""
  mae, htt = (configs[k].to_dict() for k in ("MAE", "HTT"))
  same = all(mae[k] == htt[k] for k in set(mae) | set(htt) if k not in ALIGN_KEYS)
  return int(htt["align_hold_steps"]) if same and mae["align_weight_max"] == 0 else 0


def pretrain(scale: Scale, data_dir, out: Path, log, clock: Clock) -> dict[str, Path]:
  """MAE (alpha = 0) and HTT backbones in OUT/pretrain/{mae,htt}/backbone (skipped if present),
  with the steps they share run once in OUT/pretrain/prefix when `scale.shared_prefix`."""
  from experiments.training import trainer
  from htt_jax.backbone import is_backbone

  configs = pretrain_configs(scale, data_dir)
  prefix = shared_prefix_steps(configs) if scale.shared_prefix else 0
  if scale.shared_prefix and not prefix:
    raise ValueError(f"scale {scale.name!r} asks for a shared prefix, but its MAE and HTT configs "
                     f"share no alpha = 0 steps (they must differ in {ALIGN_KEYS} alone)")
  paths = {name: out / "pretrain" / name.lower() / "backbone" for name in configs}
  prefix_dir = out / "pretrain" / "prefix"
  if prefix and not all(is_backbone(p) for p in paths.values()):
    log(f"== pretraining the {prefix} alpha = 0 steps MAE and HTT share into {prefix_dir}")
    t = time.perf_counter()
    summary = trainer.train(configs["HTT"], prefix_dir, until=prefix)
    clock.phase("pretrain shared prefix", time.perf_counter() - t)
    if summary["end_step"] != prefix:  # stopped early (Ctrl-C / SIGTERM)
      raise SystemExit(f"the shared pretraining prefix stopped at step {summary['end_step']} of "
                       f"{prefix}; run the same command again to resume")
  for name, cfg in configs.items():
    path, workdir = paths[name], paths[name].parent
    if is_backbone(path):
      log(f"== {name} backbone found at {path}: not pretraining again")
      continue
    if prefix:
      cfg.resume_from = str(prefix_dir)
    log(f"== pretraining {name} ({scale.pretrain_config}, {cfg.total_steps} steps"
        f"{f', from the shared step {prefix}' if prefix else ''}, align_weight_max="
        f"{cfg.align_weight_max} after {cfg.align_hold_steps} + {cfg.align_ramp_steps} ramp steps) "
        f"into {workdir}")
    t = time.perf_counter()
    summary = trainer.train(cfg, workdir)
    clock.phase(f"pretrain {name}", time.perf_counter() - t)
    if not is_backbone(path):  # stopped early (Ctrl-C / SIGTERM): the checkpoint resumes it
      raise SystemExit(f"pretraining {name} stopped at step {summary.get('end_step')}; run the "
                       f"same command again to resume")
  return paths


def made_with(result: dict, cfg: ProbeConfig, seeds: list[int]) -> bool:
  """Whether a saved probe result (read back from JSON) was made with `cfg` and `seeds`; the
  config is compared as JSON, where tuples become lists."""
  return (result["config"] == json.loads(json.dumps(dataclasses.asdict(cfg)))
          and result["seeds"] == list(seeds))


def _result_path(out: Path, mode: str, method: str, sensor: str, task: str) -> Path:
  return out / "probes" / mode / method / sensor / task / "result.json"


class ProbeRunner:
  """Runs (or loads the finished) probes and keeps every result by (mode, method, sensor, task)."""

  def __init__(self, scale: Scale, out: Path, log, clock: Clock, total: int):
    self.scale, self.out, self.log, self.clock = scale, out, log, clock
    self.results: dict[tuple, dict] = {}
    self.total, self.done, self.ran, self.t_ran = total, 0, 0, 0.0

  def seeds(self, mode: str) -> list[int]:
    return list(range(self.scale.finetune_seeds if mode == "finetune" else self.scale.linear_seeds))

  def run(self, method, mode: str, sensor: str, task: str, get_data) -> dict:
    """get_data() -> TaskData, called only when the result is not on disk yet."""
    from experiments.evaluation.probe import run as probes
    path = _result_path(self.out, mode, method.name, sensor, task)
    self.done += 1
    optical = method.model is not None and method.model.spec(sensor).is_optical
    cfg = self.scale.probe_config(mode, optical, task)
    result = json.loads(path.read_text()) if path.is_file() else None
    if result is not None and not made_with(result, cfg, self.seeds(mode)):
      self.log(f"  {path}: made with another probe configuration; running it again")
      result = None
    if result is None:
      data = get_data()
      t = time.perf_counter()
      result, preds = probes.probe(method, data, cfg, self.seeds(mode), log=self.log,
                                   lp_config=dataclasses.replace(self.scale.linear,
                                                                 class_balance=cfg.class_balance))
      probes.write_result(path.parent, result, data, preds)
      dt = time.perf_counter() - t
      self.clock.phase(f"probes {mode}", dt)
      self.ran, self.t_ran = self.ran + 1, self.t_ran + dt
      self.log(f"  [{self.done}/{self.total} probes; {self.clock.elapsed() / 60:.1f} min elapsed]")
    self.results[(mode, method.name, sensor, task)] = result
    return result


class TaskCache:
  """Loads a (store, task, sensor)'s windows once per normalisation (a backbone's statistics equal
  to the store's share the store-normalised copy)."""

  def __init__(self, data_dir, task: str, sensor: str, image_size: int, log):
    from data_pipelines.store import hpt_store
    self.data_dir, self.task, self.sensor, self.image_size, self.log = (data_dir, task, sensor,
                                                                        image_size, log)
    self.store_stats = hpt_store.open_dataset(data_dir).norm_stats[sensor]
    self._cache: dict = {}

  def get(self, stats):
    from experiments.evaluation.probe.data import load_task
    if stats is not None and all(np.array_equal(a, b) for a, b in zip(stats, self.store_stats)):
      stats = None
    key = None if stats is None else (np.asarray(stats[0]).tobytes(), np.asarray(stats[1]).tobytes())
    if key not in self._cache:
      t = time.perf_counter()
      self._cache[key] = load_task(self.data_dir, self.task, self.sensor, image_size=self.image_size,
                                   norm_stats=stats)
      d = self._cache[key]
      self.log(f"-- {self.sensor} {self.task}: {len(d.train)} train / {len(d.test)} test windows from "
               f"{self.data_dir} ({time.perf_counter() - t:.1f} s to load)")
    return self._cache[key]


def main_probes(runner: ProbeRunner, backbones: dict, data_dir, sensors, tasks, log) -> None:
  """Scratch / MAE / HTT x linear / finetune, and the raw-signal linear baseline, on every sensor
  and task of the main store."""
  from data_pipelines.store import hpt_store
  from experiments.evaluation.probe import run as probes
  store = hpt_store.open_dataset(data_dir)
  model_config = backbones["HTT"].model.config
  for sensor in sensors:
    methods = [probes.scratch_method(model_config, store.sensor_specs[sensor], "Scratch")]
    methods += [probes.backbone_method(bb, sensor, name, source=bb.info["_path"])
                for name, bb in backbones.items()]
    for task in tasks:
      cache = TaskCache(data_dir, task, sensor, model_config.image_size, log)
      for method in methods:
        for mode in ("linear", "finetune"):
          runner.run(method, mode, sensor, task, lambda m=method, c=cache: c.get(m.norm_stats))
      runner.run(probes.raw_method(), "linear", sensor, task, lambda c=cache: c.get(None))
      del cache


def unseen_sensor(runner: ProbeRunner, scale: Scale, backbones: dict, data_dir, out: Path, tasks,
                  log, clock: Clock) -> dict:
  """Q5: Scratch vs zero-shot (borrowed encoder) vs adapted encoder on the held-out sensor."""
  from data_pipelines.store import hpt_store
  from experiments.evaluation import adapt
  from experiments.evaluation.probe import run as probes
  from experiments.evaluation.unseen_sensor import simulate_classification
  from htt_jax.backbone import is_backbone, load_backbone

  sensor = scale.unseen_sensor
  store = hpt_store.open_dataset(data_dir)
  if sensor not in store.sensor_specs:
    log(f"== the store has no {sensor!r}: skipping the new-sensor evaluation")
    return {}
  htt = backbones["HTT"]
  info = {"sensor": sensor, "zero_shot_from": scale.zero_shot_from}
  # Labelled classification grasps of the unseen sensor (the simulator renders it only unlabelled
  # and on the rig): a separate store with the preset's sizes.
  cls_dir = out / "data" / f"{sensor}-classification"
  if "classification" in tasks and not (cls_dir / "manifest.json").is_file():
    prov = store.manifest.get("provenance", {})
    preset = prov.get("preset", {}).get("name", "small")
    t = time.perf_counter()
    log(f"== simulating {sensor} classification grasps (preset {preset!r}) into {cls_dir}")
    simulate_classification(cls_dir, sensor=sensor, preset=preset, seed=int(prov.get("seed", 0)),
                            episodes_per_object=scale.unseen_episodes_per_object, log=log)
    clock.phase("unseen-sensor data", time.perf_counter() - t)
  zs_dir = out / "backbones" / f"htt_{sensor}_zero_shot"
  ad_dir = out / "backbones" / f"htt_{sensor}_adapted"
  if not is_backbone(zs_dir):
    adapt.run_adapt(htt.info["_path"], sensor, data_dir, zs_dir, zero_shot_from=scale.zero_shot_from,
                    log=log)
  if not is_backbone(ad_dir):
    log(f"== adapting a new {sensor} encoder against HTT's frozen trunk")
    t = time.perf_counter()
    adapt.run_adapt(htt.info["_path"], sensor, data_dir, ad_dir, scale.adapt, log=log)
    clock.phase("adaptation", time.perf_counter() - t)
  variants = {"HTT zero-shot": (load_backbone(zs_dir), zs_dir),
              "HTT adapted": (load_backbone(ad_dir), ad_dir)}
  info["adapted_curve"] = variants["HTT adapted"][0].info["provenance"].get("adapted", {}).get("curve")
  model_config = htt.model.config
  for task in tasks:
    task_dir = cls_dir if task == "classification" else data_dir
    cache = TaskCache(task_dir, task, sensor, model_config.image_size, log)
    methods = [probes.scratch_method(model_config, hpt_store.open_dataset(task_dir).sensor_specs[sensor])]
    methods += [probes.backbone_method(bb, sensor, name, source=str(path))
                for name, (bb, path) in variants.items()]
    modes = ("linear", "finetune") if task in scale.unseen_finetune_tasks else ("linear",)
    for method in methods:
      for mode in modes:
        runner.run(method, mode, sensor, task, lambda m=method: cache.get(m.norm_stats))
  return info


def reproduce(data_dir, out_dir, scale_name: str = "cpu", *, sensors=SENSORS, tasks=TASKS,
              backbone_dirs: dict | None = None, unseen: bool = True, policy_tasks=(), log=print) -> dict:
  """Everything `python -m experiments.reproduce` does; returns the collected results.

  policy_tasks: closed-loop tasks (`data_pipelines.envs.TASKS`) for the Q4 table, from the HTT
  backbone (`experiments.policy.run.q4_table`, into OUT/policy/<task>/); none by default.
  """
  from experiments.evaluation.reproduce import claims as reproduce_claims
  from experiments.evaluation.reproduce import report as reproduce_report
  from experiments.evaluation.reproduce import tables as reproduce_tables
  from htt_jax.backbone import load_backbone

  if scale_name not in SCALES:
    raise KeyError(f"unknown scale {scale_name!r}; scales are {sorted(SCALES)}")
  scale = SCALES[scale_name]
  out = Path(out_dir).expanduser().resolve()
  out.mkdir(parents=True, exist_ok=True)
  clock = Clock()
  n_unseen = 3 * (len(tasks) + len([t for t in tasks if t in scale.unseen_finetune_tasks]))
  n_probe = len(sensors) * len(tasks) * (len(METHODS) * 2 + 1) + (n_unseen if unseen else 0)
  steps = ", ".join(f"{t} {scale.probe_config('finetune', True, t).steps} (optical) / "
                    f"{scale.probe_config('finetune', False, t).steps} (taxel)" for t in tasks)
  log(f"reproduce --scale {scale.name}: pretrain MAE + HTT, then {n_probe} probes (finetune "
      f"{scale.finetune_seeds} seeds x {steps} steps x {scale.finetune.batch_size}; linear "
      f"{scale.linear_seeds} seeds) into {out}")
  paths = dict(backbone_dirs or {})
  if len(paths) < 2:
    paths = {**pretrain(scale, data_dir, out, log, clock), **paths}
  backbones = {}
  for name in ("MAE", "HTT"):
    backbones[name] = load_backbone(paths[name])
    backbones[name].info["_path"] = str(Path(paths[name]).resolve())
  runner = ProbeRunner(scale, out, log, clock, n_probe)
  main_probes(runner, backbones, data_dir, sensors, tasks, log)
  unseen_info = unseen_sensor(runner, scale, backbones, data_dir, out, tasks, log, clock) if unseen else {}
  results = {"|".join(k): v for k, v in runner.results.items()}
  meta = {"scale": dataclasses.asdict(scale), "data": str(Path(data_dir).resolve()),
          "backbones": {k: str(v) for k, v in paths.items()}, "sensors": list(sensors),
          "tasks": list(tasks), "unseen": unseen_info, "wall_seconds": round(clock.elapsed(), 1),
          "cpu_seconds": round(_cpu_seconds(), 1), "phases": clock.phases}
  tables = reproduce_tables.all_tables(runner.results, sensors, meta)
  if policy_tasks:
    from experiments.policy import run as policy_run
    t = time.perf_counter()
    policy, q4 = policy_run.q4_table(paths["HTT"], out / "policy", tuple(policy_tasks), scale=scale.name, log=log)
    clock.phase("policies (Q4)", time.perf_counter() - t)
    meta["policy"] = {task: {"claim": r["claim"], "success_rate": {c: v["summary"]["success_rate"]
                                                                   for c, v in r["results"].items()}}
                      for task, r in policy.items()}
    tables = tables.rstrip("\n") + "\n\n" + q4
  claims = reproduce_claims.check_all(runner.results, sensors, meta)
  files.write_text_atomic(out / "tables.md", tables)
  files.write_text_atomic(out / "claims.md", reproduce_claims.markdown(claims))
  files.write_json_atomic(out / "results.json", {"meta": meta, "claims": claims,
                                                        "results": _slim(results)})
  files.write_text_atomic(out / "report.md", reproduce_report.markdown(
      out, tables, reproduce_claims.markdown(claims), runner.results, meta))
  log(tables)
  log(reproduce_claims.markdown(claims))
  log(f"reproduce finished in {clock.elapsed() / 60:.1f} min; phases {json.dumps(clock.phases)}")
  return {"meta": meta, "claims": claims, "results": results}


def _cpu_seconds() -> float:
  """User + system CPU time of this process (on a shared machine, wall time says little)."""
  import resource
  r = resource.getrusage(resource.RUSAGE_SELF)
  return r.ru_utime + r.ru_stime


def _slim(results: dict) -> dict:
  """Results without the bulky per-seed confusion matrices (they stay in each result.json)."""
  out = {}
  for k, r in results.items():
    r = dict(r)
    r["per_seed"] = [{kk: vv for kk, vv in s.items() if kk != "confusion"} for s in r["per_seed"]]
    out[k] = r
  return out
