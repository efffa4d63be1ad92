"""Running controllers over many seeded episodes, in batches, and counting their outcomes.

A controller is a callable `controller(env, obs, t) -> actions [num_envs, action_dim]` (t: the
control step); `expert` is the task's privileged expert, `baselines` holds the blind ones.
"""

from __future__ import annotations

import collections
import time

import numpy as np

from data_pipelines.envs import env as env_lib


def expert(env: env_lib.GripperEnv, obs: dict, t: int) -> np.ndarray:
  """The task's scripted expert (privileged state)."""
  del obs, t
  return env.expert_actions()


def run_episodes(task: str, seeds, controller, *, num_envs: int = 50, fingertips=env_lib.DEFAULT_FINGERTIPS,
                 render: bool = False, **env_kwargs) -> dict:
  """Runs `controller` once from every seed, `num_envs` episodes at a time.

  Rendering changes no outcome (the sensors draw from their own random streams), so success
  rates of controllers that ignore touch are measured with `render=False`.

  Returns:
    {"outcomes": [N] str per seed, "counts": {outcome: n}, "success_rate": float,
     "steps": [N] control steps per episode, "seconds": wall time in all (set-up and resets
     included), "step_ms" / "step_cpu_ms": wall / CPU (this process, all threads) ms per batched
     control step (controller and env.step only), "batch_steps"}.
  """
  seeds = np.asarray(seeds, np.int64)
  outcomes, steps, batch_steps = [], [], 0
  start = time.perf_counter()
  loop_wall = loop_cpu = 0.0  # controller + env.step only: no environment set-up or reset
  env = None
  for i in range(0, len(seeds), num_envs):
    chunk = seeds[i:i + num_envs]
    if env is None or env.num_envs != len(chunk):
      env = env_lib.make(task, len(chunk), fingertips, render=render, **env_kwargs)
    obs = env.reset(chunk)
    wall, cpu = time.perf_counter(), time.process_time()
    for t in range(env.spec.max_steps):
      obs, done, info = env.step(controller(env, obs, t))
      batch_steps += 1
      if done.all():
        break
    loop_wall, loop_cpu = loop_wall + time.perf_counter() - wall, loop_cpu + time.process_time() - cpu
    outcomes += list(info["outcome"])
    steps += list(info["steps"])
  seconds = time.perf_counter() - start
  counts = collections.Counter(str(o) for o in outcomes)
  return {"outcomes": np.array(outcomes), "counts": dict(sorted(counts.items())),
          "success_rate": counts.get("success", 0) / max(len(outcomes), 1), "steps": np.array(steps),
          "seconds": seconds, "step_ms": 1000 * loop_wall / max(batch_steps, 1),
          "step_cpu_ms": 1000 * loop_cpu / max(batch_steps, 1), "batch_steps": batch_steps}
