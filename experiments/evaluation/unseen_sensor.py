"""Labelled classification data for the simulator's held-out sensor (paper Q5 evaluation).

HPT-sim renders the unseen optical sensor (`gelsight`) only as unlabelled pretrain grasps and on
the force/slip rig; classifying objects with it needs grasps of the 20 classification objects.
This writes them as a separate HPT store (split `classification`, folds as the simulator assigns
them: 20 % test, 20 % val, the rest train), with the same object library, motions, window stride
and optical resolution as the simulator preset, built from the simulator's own episode model
(`sim_episodes.single_episode`). Seeds are disjoint from the main dataset's.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path

import numpy as np

SEED_CODE = 77  # episode seeds (seed, SEED_CODE, object, repeat) are not used by the main plan


def simulate_classification(out_dir, *, sensor: str = "gelsight", preset: str = "small", seed: int = 0,
                            episodes_per_object: int | None = None, seconds: float | None = None,
                            log=print) -> Path:
  """Writes a single-sensor classification store to `out_dir` (atomically) and returns its path.

  Args:
    out_dir: directory to create (replaced if it exists).
    sensor: an optical or taxel sensor the simulator can render.
    preset: simulator preset whose sizes are used (optical shape, episodes per object, seconds).
    seed: random seed.
    episodes_per_object: override of the preset's classification episodes per object.
    seconds: override of the preset's classification episode duration.
  """
  from data_pipelines.sim import episodes as sim_episodes
  from data_pipelines.sim import objects as sim_objects
  from data_pipelines.sim import simulator
  from data_pipelines.sim.motions import MOTIONS
  from data_pipelines.store import hpt_store, temp_siblings
  from htt_jax import sensors as sensor_registry

  p = simulator.PRESETS[preset]
  n = episodes_per_object or p.classification_episodes
  duration = seconds or p.classification_seconds
  out = Path(out_dir)
  tmp = temp_siblings.new(out.parent, f".{out.name}.tmp-")
  rng = np.random.default_rng([seed, SEED_CODE])
  t0 = time.perf_counter()

  def episodes():
    for obj in sim_objects.CLASSIFICATION_OBJECTS:
      folds = simulator.assign_folds(n, rng)
      for r in range(n):
        ep = sim_episodes.single_episode(
            f"classification-{sensor}/{obj.object_id:02d}-{r:02d}", sensor, obj, MOTIONS[r % 3],
            duration, p.window_stride_s, p.optical_shape, (seed, SEED_CODE, obj.object_id, r))
        yield dataclasses.replace(ep, split="classification", fold=folds[r], object_id=obj.object_id)
      log(f"  {sensor} classification grasps: object {obj.object_id + 1}/"
          f"{len(sim_objects.CLASSIFICATION_OBJECTS)} ({time.perf_counter() - t0:.0f} s)")

  try:
    hpt_store.write_shard(tmp, f"classification-{sensor}", episodes())
    hpt_store.finalize_dataset(tmp, pairs=[], provenance={
        "generator": f"{simulator.SIM_VERSION} + experiments.evaluation.unseen_sensor",
        "preset": dataclasses.asdict(p), "seed": int(seed), "sensor": sensor,
        "episodes_per_object": n, "seconds": duration,
        "classification_objects": list(sim_objects.CLASS_NAMES),
        "spec": dataclasses.asdict(sensor_registry.get(sensor))})
    if out.exists():
      shutil.rmtree(out)
    os.replace(tmp, out)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return out
