"""Blind controllers: what a policy that sees only qpos can do at best, without touch or force.

  * `OpenLoop`: replays one action sequence in every episode, e.g. `mean_expert_actions`, the
    expert's mean action at each control step over seeded episodes (a qpos-only behaviour clone
    can learn at most this much: qpos is the same whatever the object, until the outcome);
  * `FixedGrip`: the same sequence with the grip target replaced by one force for every object;
    `best_fixed_grip` tries a range of them.
"""

from __future__ import annotations

import numpy as np

from data_pipelines.envs import env as env_lib
from data_pipelines.envs import gripper, rollout


class OpenLoop:
  """Plays actions[t] ([T, A]) at step t in every episode; past the end, the last row."""

  def __init__(self, actions: np.ndarray):
    self.actions = np.asarray(actions, np.float32)

  def __call__(self, env, obs, t: int) -> np.ndarray:
    return np.repeat(self.actions[min(t, len(self.actions) - 1)][None], env.num_envs, axis=0)


class FixedGrip(OpenLoop):
  """`OpenLoop` with the grip target held at `grip_n` newtons throughout."""

  def __init__(self, actions: np.ndarray, grip_n: float):
    actions = np.array(actions, np.float32)
    actions[:, 0] = 2 * np.sqrt(grip_n / gripper.GRIP_MAX_N) - 1
    super().__init__(actions)
    self.grip_n = grip_n


def mean_expert_actions(task: str, seeds, fingertips=env_lib.DEFAULT_FINGERTIPS, num_envs: int = 50) -> np.ndarray:
  """[max_steps, A] the expert's action at each step, averaged over the episodes of `seeds` (an
  episode that has ended contributes its last action)."""
  seeds = np.asarray(seeds, np.int64)
  total = None
  for i in range(0, len(seeds), num_envs):
    env = env_lib.make(task, len(seeds[i:i + num_envs]), fingertips, render=False)
    env.reset(seeds[i:i + num_envs])
    last = env.expert_actions()
    rows = []
    for _ in range(env.spec.max_steps):
      running = ~env.step(last)[1]
      rows.append(last.copy())
      last = np.where(running[:, None], env.expert_actions(), last)
    chunk = np.stack(rows).sum(axis=1)
    total = chunk if total is None else total + chunk
  return (total / len(seeds)).astype(np.float32)


def best_fixed_grip(task: str, seeds, grips_n, sequence: np.ndarray, **kwargs) -> tuple[float, dict]:
  """(the grip of `grips_n` with the highest success rate on `seeds`, {grip: run_episodes result})."""
  results = {float(g): rollout.run_episodes(task, seeds, FixedGrip(sequence, g), **kwargs) for g in grips_n}
  best = max(results, key=lambda g: results[g]["success_rate"])
  return best, results
