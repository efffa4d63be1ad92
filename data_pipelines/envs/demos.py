"""Expert demonstrations for behaviour cloning: record (`record_demos`), save and load.

A demonstration is one successful expert episode as per-step arrays (T = its control steps):
  qpos [T, Q], wrench [T, 2, 6], actions [T, A] (float32): the observation before step t and the
    action taken at step t;
  tactile: per fingertip [T, *window], the raw window observed before step t (read-only views
    into `frames`, the fingertip's frame stream: consecutive windows overlap);
  reference: per fingertip [*frame], the contact-free frame; frames_per_step: per fingertip;
  outcome ("success"), seed, task, fingertips.
Demonstration episodes use seeds `demo_seeds(seed, n)`, far from the 0..10^9 that evaluation
rollouts use, so a policy is never evaluated on an episode it was trained on.

Files are one .npz (no pickles), written to a temporary sibling and renamed into place, so a
reader sees the old file or the new one; a damaged file is refused with `DemoFileError` naming it.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from data_pipelines.envs import env as env_lib
from data_pipelines.envs import tasks
from data_pipelines.store import temp_siblings

FORMAT = "htt-envs-demos-1"
DEMO_SEED_BASE = 10 ** 9  # demonstration seeds start here; evaluation seeds stay below
_PER_STEP = ("qpos", "wrench", "actions")


class DemoFileError(ValueError):
  """A demonstration file that cannot be read back (names the file)."""


def demo_seeds(seed: int, count: int) -> np.ndarray:
  """The episode seeds demonstrations are drawn from, in order: seed's own block of 10^6."""
  return DEMO_SEED_BASE + int(seed) * 10 ** 6 + np.arange(count, dtype=np.int64)


def windows(frames: np.ndarray, window: int, frames_per_step: int, steps: int) -> np.ndarray:
  """[steps, window, *frame] read-only views of a frame stream: window t starts at frame t * frames_per_step."""
  view = np.lib.stride_tricks.sliding_window_view(frames, window, axis=0)[::frames_per_step][:steps]
  return np.moveaxis(view, -1, 1)


def record_demos(task: str, num_demos: int, seed: int = 0, fingertips=env_lib.DEFAULT_FINGERTIPS, *,
                 num_envs: int = 25, max_episodes: int | None = None, **env_kwargs) -> list[dict]:
  """The first `num_demos` successful expert episodes among `demo_seeds(seed, ...)` (deterministic).

  Episodes run `num_envs` at a time; raises RuntimeError if `max_episodes` (default 3 x num_demos
  + num_envs) pass without enough successes.
  """
  if num_demos < 1:
    raise ValueError(f"num_demos must be >= 1, got {num_demos}")
  max_episodes = max_episodes or 3 * num_demos + num_envs
  env = env_lib.make(task, num_envs, fingertips, **env_kwargs)
  if not env.render:
    raise ValueError("record_demos needs the tactile windows: render must stay on")
  demos, tried = [], 0
  while len(demos) < num_demos:
    if tried >= max_episodes:
      raise RuntimeError(f"record_demos({task!r}): only {len(demos)} successful expert episodes in {tried}")
    seeds = demo_seeds(seed, tried + num_envs)[tried:]
    tried += num_envs
    demos += [d for d in _record_batch(env, seeds) if d["outcome"] == "success"]
  return demos[:num_demos]


def _record_batch(env: env_lib.GripperEnv, seeds: np.ndarray) -> list[dict]:
  obs = env.reset(seeds)
  n = env.num_envs
  steps = np.zeros(n, np.int64)
  logs = {key: [[] for _ in range(n)] for key in _PER_STEP}
  streams = [[[w[e]] for e in range(n)] for w in obs["tactile"]]
  references = [r.copy() for r in obs["reference"]]
  done = np.zeros(n, bool)
  for _ in range(env.spec.max_steps):
    actions = env.expert_actions()
    running = np.flatnonzero(~done)
    for e in running:
      logs["qpos"][e].append(obs["qpos"][e])
      logs["wrench"][e].append(obs["wrench"][e])
      logs["actions"][e].append(actions[e])
    obs, done, info = env.step(actions)
    steps[running] += 1
    for i, k in enumerate(env.frames_per_step):
      for e in running:
        streams[i][e].append(obs["tactile"][i][e, -k:])
    if done.all():
      break
  out = []
  for e in range(n):
    t = int(steps[e])
    frames = tuple(np.concatenate(streams[i][e])[:env.fingers[i].window_shape[0] + (t - 1) * k]
                   for i, k in enumerate(env.frames_per_step))
    out.append(_demo(env.spec.task, env.spec.fingertips, int(seeds[e]), str(info["outcome"][e]),
                     {key: np.stack(logs[key][e]).astype(np.float32) for key in _PER_STEP},
                     frames, tuple(r[e] for r in references), tuple(env.frames_per_step),
                     tuple(f.window_shape[0] for f in env.fingers)))
  return out


def _demo(task, fingertips, seed, outcome, per_step, frames, reference, frames_per_step, window) -> dict:
  t = len(per_step["actions"])
  return {"task": task, "fingertips": tuple(fingertips), "seed": seed, "outcome": outcome, **per_step,
          "tactile": tuple(windows(f, w, k, t) for f, w, k in zip(frames, window, frames_per_step)),
          "reference": tuple(reference), "frames": tuple(frames), "frames_per_step": tuple(frames_per_step)}


def save_demos(path, demos: list[dict]) -> Path:
  """Writes `demos` (from `record_demos`) to `path` (.npz) atomically; returns the path."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  arrays, manifest = {}, []
  for i, d in enumerate(demos):
    manifest.append({"task": d["task"], "fingertips": list(d["fingertips"]), "seed": int(d["seed"]),
                     "outcome": d["outcome"], "steps": len(d["actions"]),
                     "frames_per_step": list(d["frames_per_step"]),
                     "window": [int(w.shape[1]) for w in d["tactile"]]})
    for key in _PER_STEP:
      arrays[f"demo{i}.{key}"] = np.asarray(d[key])
    for j in range(len(d["frames"])):
      arrays[f"demo{i}.frames{j}"] = np.asarray(d["frames"][j])
      arrays[f"demo{i}.reference{j}"] = np.asarray(d["reference"][j])
  arrays["manifest"] = np.array(json.dumps({"format": FORMAT, "demos": manifest}))
  tmp = temp_siblings.new(path.parent, f".{path.name}.tmp-")
  try:
    with open(tmp, "wb") as f:
      np.savez(f, **arrays)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  finally:
    tmp.unlink(missing_ok=True)
  return path


def load_demos(path) -> list[dict]:
  """The demonstrations saved in `path`; DemoFileError (naming the file) if it is damaged."""
  path = Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"no demonstration file at {path}")
  try:
    with np.load(path, allow_pickle=False) as z:
      manifest = json.loads(str(z["manifest"][()]))
      if manifest.get("format") != FORMAT:
        raise DemoFileError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
      demos = []
      for i, m in enumerate(manifest["demos"]):
        per_step = {key: z[f"demo{i}.{key}"] for key in _PER_STEP}
        frames = tuple(z[f"demo{i}.frames{j}"] for j in range(len(m["window"])))
        reference = tuple(z[f"demo{i}.reference{j}"] for j in range(len(m["window"])))
        t = m["steps"]
        needed = [w + (t - 1) * k for w, k in zip(m["window"], m["frames_per_step"])]
        if any(len(v) != t for v in per_step.values()) or [len(f) for f in frames] != needed:
          raise DemoFileError(f"{path}: demonstration {i} holds arrays of inconsistent lengths "
                              f"({ {k: len(v) for k, v in per_step.items()} }, frames {[len(f) for f in frames]}, "
                              f"expected {t} steps and frames {needed})")
        if m["outcome"] not in tasks.OUTCOMES:
          raise DemoFileError(f"{path}: demonstration {i} has an unknown outcome {m['outcome']!r}")
        demos.append(_demo(m["task"], m["fingertips"], m["seed"], m["outcome"], per_step, frames, reference,
                           tuple(m["frames_per_step"]), tuple(m["window"])))
      return demos
  except DemoFileError:
    raise
  except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile, zlib.error) as e:
    raise DemoFileError(f"{path}: not a readable demonstration file ({type(e).__name__}: {e})") from e
