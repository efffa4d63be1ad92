"""The Q4 table for one task (`python -m experiments.policy`): expert demonstrations, one policy per
observation condition and seed, batched seeded rollouts, results and pictures.

    python -m experiments.policy --task lift --obs qpos,wrench,htt,random --backbone runs/htt_cpu/backbone \
        --demos 50 --seeds 3 --rollouts 50 --out runs/policy_lift

Demonstrations are recorded once (`data_pipelines.envs.record_demos`) and cached; every policy of
the run learns from the same successful ones. Rollouts use environment seeds from
ROLLOUT_SEED_BASE on, the same episodes for every seed and condition (a paired comparison) and
disjoint from the demonstrations' seeds. Every finished (condition, seed) is kept in
OUT/runs/<condition>/seed<k>.json: rerunning the command with the same settings resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from experiments.policy import data as policy_data
from experiments.policy import report
from experiments.policy.act import PolicyConfig
from experiments.policy.data import EMBEDDING_CONDITIONS, PolicyError
from experiments.policy.rollout import Episodes, run_episodes
from experiments.policy.train import TrainConfig, predictor, train_policy
from experiments.runtime import files

# Evaluation episodes: below the demonstrations' seeds (data_pipelines.envs.demos.DEMO_SEED_BASE = 10^9),
# and checked against them (`check_seeds_disjoint`).
ROLLOUT_SEED_BASE = 1_000_000


@dataclasses.dataclass(frozen=True)
class RunConfig:
  """One policy table.

  Attributes:
    task: an environment task (`data_pipelines.envs.TASKS`).
    conditions: observation conditions (`data.CONDITIONS`).
    backbone: exported backbone directory (needed by htt and random).
    demos: expert demonstrations to record; demo_seed: their seed.
    seeds: policies per condition (seeds 0 .. seeds - 1: initialisation and batch order).
    rollouts: evaluation episodes per policy.
    fingertips: the gripper's two fingertip sensors.
    encoder_for: ((sensor, source), ...): fingertips embedded zero-shot by another encoder.
    embedding: which embedding tokens the policy sees (`data.EMBEDDINGS`: tokens, spatial, pooled).
    random_init_seed: the random-init control's weights.
    ensemble_m: temporal ensembling weight decay m (w_i = exp(-m i)).
    demo_cache: demonstration file (default OUT/demos/<task>-...).
  """

  task: str
  conditions: tuple[str, ...] = ("qpos", "wrench", "htt", "random")
  backbone: str | None = None
  demos: int = 50
  demo_seed: int = 0
  seeds: int = 3
  rollouts: int = 50
  fingertips: tuple[str, ...] = ("gsmini", "xela")
  encoder_for: tuple[tuple[str, str], ...] = ()
  embedding: str = "spatial"
  random_init_seed: int = 0
  ensemble_m: float = 0.01
  policy: PolicyConfig = PolicyConfig()
  train: TrainConfig = TrainConfig()
  demo_cache: str | None = None

  def fingerprint(self, condition: str) -> str:
    """What a (condition, seed) result depends on: everything except the list of seeds and of
    conditions (so adding either reuses finished results)."""
    d = dataclasses.asdict(self)
    for k in ("conditions", "seeds", "demo_cache"):
      d.pop(k)
    d["condition"] = condition
    if condition not in EMBEDDING_CONDITIONS:
      for k in ("backbone", "encoder_for", "embedding", "random_init_seed"):
        d.pop(k)
    elif condition == "htt":
      d.pop("random_init_seed")
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def check_task(task: str) -> None:
  from data_pipelines import envs

  if task not in envs.TASKS:
    raise PolicyError(f"unknown task {task!r}; the environments have {list(envs.TASKS)}")


def demo_path(cfg: RunConfig, out_dir: Path) -> Path:
  if cfg.demo_cache:
    return Path(cfg.demo_cache)
  return out_dir / "demos" / f"{cfg.task}-{cfg.demos}demos-seed{cfg.demo_seed}-{'-'.join(cfg.fingertips)}.npz"


def load_or_record_demos(cfg: RunConfig, out_dir: Path, log=print) -> tuple[list, dict]:
  """The expert's demonstrations (cached at `demo_path`) -> (all of them, provenance)."""
  from data_pipelines import envs

  path = demo_path(cfg, out_dir)
  t0 = time.perf_counter()
  demos = None
  if path.exists():
    try:
      demos = envs.load_demos(path)
    except envs.DemoFileError as e:
      raise PolicyError(f"{e}; delete it to record the demonstrations again") from e
    if len(demos) != cfg.demos:
      log(f"{path} holds {len(demos)} demonstrations, not {cfg.demos}: recording again")
      demos = None
    else:
      log(f"loaded {len(demos)} demonstrations from {path}")
  if demos is None:
    log(f"recording {cfg.demos} expert demonstrations of {cfg.task!r} (seed {cfg.demo_seed}, fingertips "
        f"{list(cfg.fingertips)})")
    demos = envs.record_demos(cfg.task, cfg.demos, seed=cfg.demo_seed, fingertips=cfg.fingertips)
    path.parent.mkdir(parents=True, exist_ok=True)
    envs.save_demos(path, demos)
  return demos, {"path": str(path), "seconds": round(time.perf_counter() - t0, 2)}


def check_seeds_disjoint(demos, rollout_seeds) -> None:
  """Demonstrations that carry their environment seed must not share one with a rollout."""
  demo_seeds = {int(d["seed"]) for d in demos if "seed" in d}
  shared = sorted(demo_seeds & {int(s) for s in rollout_seeds})
  if shared:
    raise PolicyError(f"rollout seeds {shared[:5]} are also demonstration seeds")


def embedders_for(cfg: RunConfig) -> dict[str, policy_data.Embedder]:
  """One embedder per embedding condition of the run (errors about the backbone come first)."""
  encoder_for = dict(cfg.encoder_for)
  out = {}
  backbone = None
  for c in cfg.conditions:
    if c in EMBEDDING_CONDITIONS:
      if backbone is None and cfg.backbone is not None:
        from htt_jax.backbone import load_backbone
        try:
          backbone = load_backbone(cfg.backbone)
        except (FileNotFoundError, ValueError) as e:  # no backbone.json / another format
          raise PolicyError(f"--backbone: {e}") from e
      out[c] = policy_data.make_embedder(c, backbone, cfg.fingertips, encoder_for=encoder_for, reduce=cfg.embedding,
                                         random_seed=cfg.random_init_seed, backbone_dir=cfg.backbone)
  return out


def featurizer(condition: str, normalizer: policy_data.Normalizer, embedder: policy_data.Embedder | None):
  return lambda obs: normalizer(policy_data.observation_features(obs, condition, embedder))


def evaluate(cfg: RunConfig, condition: str, params, normalizer: policy_data.Normalizer, embedder, *, action_dim: int,
             record: bool) -> tuple[Episodes, float]:
  """`cfg.rollouts` episodes of one trained policy in one batched environment -> (episodes, seconds)."""
  from data_pipelines import envs

  t0 = time.perf_counter()
  # Rendering changes no outcome (the sensors draw from their own random streams): a policy that
  # does not read the tactile windows runs without them, unless its frames are wanted for a strip.
  render = condition in EMBEDDING_CONDITIONS or record
  env = envs.make(cfg.task, cfg.rollouts, fingertips=cfg.fingertips, render=render)
  seeds = ROLLOUT_SEED_BASE + np.arange(cfg.rollouts)
  episodes = run_episodes(env, seeds, predictor(action_dim, cfg.policy, cfg.train, params),
                          featurizer(condition, normalizer, embedder), ensemble_m=cfg.ensemble_m,
                          chunk=cfg.policy.chunk, record=record)
  return episodes, time.perf_counter() - t0


def seed_result(seed: int, trained, episodes: Episodes, rollout_seconds: float) -> dict:
  counts = report.count(str(o) for o in episodes.outcome)
  return {"seed": seed, "success_rate": 100.0 * counts.get("success", 0) / len(episodes.outcome),
          "outcomes": {k: counts[k] for k in report.outcome_names(counts)},
          "mean_length": float(np.mean(episodes.length)),
          "train_loss_first": trained.losses[0][1], "train_loss_last": trained.losses[-1][1],
          "train_seconds": round(trained.seconds, 2), "train_first_step_seconds": round(trained.first_step_seconds, 2),
          "rollout_seconds": round(rollout_seconds, 2),
          "rollout_breakdown_seconds": episodes.seconds}


def run_condition(cfg: RunConfig, condition: str, demos: list, action_dim: int, embedder, out_dir: Path,
                  log=print, qpos_names=None) -> dict:
  """Trains and evaluates `cfg.seeds` policies of one condition; keeps each finished seed."""
  fingerprint = cfg.fingerprint(condition)
  done_dir = out_dir / "runs" / condition
  per_seed, data, strip = [], None, None
  embed_seconds = None
  for seed in range(cfg.seeds):
    kept = done_dir / f"seed{seed}.json"
    if kept.exists():
      saved = json.loads(kept.read_text())
      if saved.get("fingerprint") == fingerprint:
        per_seed.append(saved["result"])
        log(f"  {condition} seed {seed}: kept from {kept} (success {saved['result']['success_rate']:.0f} %)")
        continue
    if data is None:
      t0 = time.perf_counter()
      data = policy_data.demo_set(demos, condition, cfg.policy.chunk, embedder)
      embed_seconds = round(time.perf_counter() - t0, 2)
      shapes = {k: [list(x.shape[1:]) for x in v] if isinstance(v, tuple) else list(v.shape[1:])
                for k, v in data.features.items()}
      log(f"  {condition}: {len(data)} training frames, features {shapes} ({embed_seconds:.1f} s)")
    trained = train_policy(data, action_dim, cfg.policy, cfg.train, seed)
    episodes, seconds = evaluate(cfg, condition, trained.params, data.normalizer, embedder, action_dim=action_dim,
                                 record=seed == 0)
    result = seed_result(seed, trained, episodes, seconds)
    log(f"  {condition} seed {seed}: success {result['success_rate']:.0f} % {result['outcomes']} "
        f"(L1 {result['train_loss_first']:.3f} -> {result['train_loss_last']:.3f}; train "
        f"{trained.seconds:.0f} s, {cfg.rollouts} rollouts {seconds:.0f} s)")
    if seed == 0:
      picks = report.pick_episodes(episodes.outcome)
      png = report.strip_png(episodes, picks, cfg.fingertips, f"{cfg.task}: {report.LABELS[condition]} (seed 0)",
                             qpos_names=qpos_names)
      files.write_bytes_atomic(out_dir / "strips" / f"{condition}.png", png)
      strip = f"strips/{condition}.png"
      result["strip_episodes"] = {k: (None if v is None else int(episodes.seeds[v])) for k, v in picks.items()}
    files.write_json_atomic(kept, {"fingerprint": fingerprint, "result": result})
    per_seed.append(result)
  if strip is None and (out_dir / "strips" / f"{condition}.png").exists():
    strip = f"strips/{condition}.png"
  return {"per_seed": per_seed, "summary": report.summarize(per_seed), "strip": strip,
          "demo_features_seconds": embed_seconds,
          "embedder": embedder.source if embedder is not None else None}


def run_policy(cfg: RunConfig, out_dir, log=print) -> dict:
  """The whole table: writes OUT/result.json, OUT/result.md, OUT/strips/<condition>.png."""
  from data_pipelines import envs

  t_start = time.perf_counter()
  log = log or (lambda *_: None)
  out_dir = Path(out_dir)
  check_task(cfg.task)
  counts = {"--seeds": cfg.seeds, "--rollouts": cfg.rollouts, "--demos": cfg.demos, "--steps": cfg.train.steps,
            "--batch_size": cfg.train.batch_size, "--chunk": cfg.policy.chunk}
  bad = {k: v for k, v in counts.items() if v < 1}
  if bad:
    raise PolicyError(f"{', '.join(f'{k} {v}' for k, v in bad.items())}: must be >= 1")
  try:
    spec = envs.make(cfg.task, 1, fingertips=cfg.fingertips).spec
  except ValueError as e:
    raise PolicyError(str(e)) from e
  embedders = embedders_for(cfg)
  demos, demo_info = load_or_record_demos(cfg, out_dir, log)
  good = [d for d in demos if str(d["outcome"]) == "success"]
  if not good:
    raise PolicyError(f"none of the {len(demos)} expert demonstrations of {cfg.task!r} succeeded")
  rollout_seeds = ROLLOUT_SEED_BASE + np.arange(cfg.rollouts)
  check_seeds_disjoint(demos, rollout_seeds)
  log(f"{len(good)} of {len(demos)} demonstrations succeeded ({sum(len(d['actions']) for d in good)} frames)")
  results = {}
  for condition in cfg.conditions:
    log(f"condition {condition}:")
    results[condition] = run_condition(cfg, condition, good, spec.action_dim, embedders.get(condition),
                                       out_dir, log, qpos_names=getattr(spec, "qpos_names", None))
  result = {
      "task": cfg.task, "success_criterion": getattr(spec, "success", ""), "fingertips": list(cfg.fingertips),
      "conditions": list(cfg.conditions), "backbone": cfg.backbone, "seeds": list(range(cfg.seeds)),
      "rollouts": cfg.rollouts, "rollout_seeds": [int(rollout_seeds[0]), int(rollout_seeds[-1]) + 1],
      "embedding": cfg.embedding, "encoder_for": dict(cfg.encoder_for),
      "ensemble_m": cfg.ensemble_m, "policy": dataclasses.asdict(cfg.policy), "train": dataclasses.asdict(cfg.train),
      "env": {"action_dim": spec.action_dim, "qpos_dim": spec.qpos_dim, "control_hz": spec.control_hz,
              "max_steps": spec.max_steps},
      "demos": {**demo_info, "recorded": len(demos), "used": len(good), "seed": cfg.demo_seed,
                "frames": int(sum(len(d["actions"]) for d in good)),
                "outcomes": report.count(str(d["outcome"]) for d in demos)},
      "results": results, "seconds": round(time.perf_counter() - t_start, 1),
  }
  result["claim"] = report.claim(result)
  files.write_json_atomic(out_dir / "result.json", result)
  files.write_text_atomic(out_dir / "result.md", report.markdown(result))
  log(f"wrote {out_dir / 'result.json'} and result.md ({result['seconds']:.0f} s)")
  return result


# What `experiments.reproduce --scale NAME --policy_tasks ...` runs per task (RunConfig fields).
REPRODUCE_SCALES = {
    "tiny": {"demos": 2, "seeds": 1, "rollouts": 2, "train": TrainConfig(steps=20, warmup_steps=2)},
    "cpu": {},
    "paper": {},
}


def q4_table(backbone_dir, out_dir, tasks, *, scale: str = "cpu", log=print) -> tuple[dict, str]:
  """The Q4 table of `experiments.reproduce`: `run_policy` for every task with the backbone
  (all four conditions) into OUT/<task>/ -> (results by task, Markdown)."""
  if scale not in REPRODUCE_SCALES:
    raise PolicyError(f"no policy settings for scale {scale!r}; scales: {sorted(REPRODUCE_SCALES)}")
  results = {}
  for task in tasks:
    log(f"== Q4 policies on {task!r} with backbone {backbone_dir}")
    cfg = RunConfig(task=task, backbone=str(backbone_dir), **REPRODUCE_SCALES[scale])
    results[task] = run_policy(cfg, Path(out_dir) / task, log)
  return results, report.q4_markdown(results)
