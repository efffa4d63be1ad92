"""Closed-loop episodes of a policy, batched over environments, with ACT's temporal ensembling.

At every control step the policy predicts a chunk of K actions; the action executed at step t
averages every prediction made for t, one from each of the last K chunks, with weights
w_i = exp(-m i), i = 0 for the oldest prediction (ACT §IV-B; m = 0.01 in the paper).
"""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import Callable

import numpy as np


def ensemble_weights(num: int, m: float) -> np.ndarray:
  """w_i = exp(-m i) / sum_j exp(-m j), i = 0 .. num - 1, i = 0 the oldest prediction."""
  w = np.exp(-float(m) * np.arange(num, dtype=np.float64))
  return (w / w.sum()).astype(np.float32)


class TemporalEnsemble:
  """The last K chunks of every environment and their weighted average for the current step.

  history[:, j] is the chunk predicted j steps ago; its entry j is its prediction for now.
  """

  def __init__(self, num_envs: int, chunk: int, action_dim: int, m: float):
    self.chunk, self.m = chunk, m
    self.history_NxJxKxA = np.zeros((num_envs, chunk, chunk, action_dim), np.float32)
    self.count = 0

  def add(self, chunk_NxKxA) -> None:
    chunk_NxKxA = np.asarray(chunk_NxKxA, np.float32)
    if chunk_NxKxA.shape != self.history_NxJxKxA.shape[:1] + self.history_NxJxKxA.shape[2:]:
      raise ValueError(f"chunk of shape {chunk_NxKxA.shape}, expected "
                       f"{self.history_NxJxKxA.shape[:1] + self.history_NxJxKxA.shape[2:]}")
    self.history_NxJxKxA = np.roll(self.history_NxJxKxA, 1, axis=1)
    self.history_NxJxKxA[:, 0] = chunk_NxKxA
    self.count += 1

  def action(self) -> np.ndarray:
    """[n, A]: the weighted mean of the predictions for the current step."""
    if self.count == 0:
      raise ValueError("no chunk added yet")
    ages = np.arange(min(self.count, self.chunk))  # newest (age 0) first
    candidates_NxJxA = self.history_NxJxKxA[:, ages, ages]
    w = ensemble_weights(len(ages), self.m)[::-1]  # weights are oldest first, candidates newest first
    return np.einsum("j,nja->na", w, candidates_NxJxA)


@dataclasses.dataclass
class Episodes:
  """What a batch of episodes did.

  Attributes:
    seeds: [n] environment seeds.
    outcome: [n] the outcome at termination (success, slip, crush, timeout, ...).
    length: [n] control steps until termination.
    seconds: wall time spent in featurize (embeddings included), the policy and the environment.
    trace: per step, stacked over steps ([n, T, ...]) when recorded, else {}: qpos, wrench,
      action, and thumb0, thumb1, ... (each fingertip's last frame of its window, minus its
      reference; optical frames subsampled to <= 80 px wide).
  """

  seeds: np.ndarray
  outcome: np.ndarray
  length: np.ndarray
  seconds: dict
  trace: dict


def _thumbnail(window, reference) -> np.ndarray:
  """The last frame of each window minus its reference: optical [n, h, w, 3] float16 (subsampled),
  taxel [n, C] float32."""
  last = np.asarray(window)[:, -1].astype(np.float32)
  ref = np.asarray(reference, np.float32)
  diff = last - ref.reshape((len(last),) + last.shape[1:]) if ref.ndim == last.ndim else last - ref
  if diff.ndim == 4:  # optical
    stride = max(1, int(np.ceil(diff.shape[2] / 80)))
    return diff[:, ::stride, ::stride].astype(np.float16)
  return diff


def run_episodes(env, seeds, policy: Callable, featurize: Callable, *, ensemble_m: float,
                 chunk: int, record: bool = False) -> Episodes:
  """Runs len(seeds) episodes at once in `env` (made with num_envs = len(seeds)).

  policy(features) -> [n, K, A] action chunks; featurize(obs) -> the policy's features. Each
  environment's outcome is the one reported at its first `done`; environments that finish early
  keep being stepped (their actions no longer matter) until all are done or max_steps.
  """
  seeds = np.asarray(seeds, np.int64)
  n = len(seeds)
  spec = env.spec
  obs = env.reset(seeds)
  ensemble = TemporalEnsemble(n, chunk, spec.action_dim, ensemble_m)
  outcome = np.full(n, "timeout", dtype=object)
  length = np.full(n, spec.max_steps, np.int64)
  finished = np.zeros(n, bool)
  trace = collections.defaultdict(list)
  seconds = {"featurize": 0.0, "policy": 0.0, "env": 0.0}
  clock = time.perf_counter
  for t in range(spec.max_steps):
    t0 = clock()
    features = featurize(obs)
    t1 = clock()
    ensemble.add(policy(features))
    t2 = clock()
    action = np.clip(ensemble.action(), -1.0, 1.0).astype(np.float32)
    if record:
      trace["qpos"].append(np.asarray(obs["qpos"], np.float32))
      trace["wrench"].append(np.asarray(obs["wrench"], np.float32))
      trace["action"].append(action)
      for f in range(len(obs["tactile"])):
        trace[f"thumb{f}"].append(_thumbnail(obs["tactile"][f], obs["reference"][f]))
    t3 = clock()
    obs, done, info = env.step(action)
    seconds["featurize"] += t1 - t0
    seconds["policy"] += t2 - t1
    seconds["env"] += clock() - t3
    new = np.asarray(done, bool) & ~finished
    outcome[new] = np.asarray(info["outcome"], dtype=object)[new]
    length[new] = t + 1
    finished |= new
    if finished.all():
      break
  trace = {k: np.stack(v, axis=1) for k, v in trace.items()}
  return Episodes(seeds=seeds, outcome=outcome.astype(str), length=length,
                  seconds={k: round(v, 3) for k, v in seconds.items()}, trace=trace)
