"""What the trainer's periodic events cost outside the step, as JSON: a checkpoint save and a
reconstruction figure, each timed where the loop waits for it and where it runs beside the loop.

Usage:
  python -m benchmarks.events --config experiments/configs/htt_cpu.py --repeats 4 --json

On the config's initial state (the cost does not depend on the values): `repeats` times, a
`Checkpointer.save` (blocking part: what the loop waits for, packing included) and its
background part (`wait` after it), then `TrainingReconstructions.save` (blocking part) and the
drawing on its thread. Wall and process CPU seconds for each. The first repeat includes one-time
costs (fresh packing buffers, matplotlib's first import); `steady` is the median of the others.
The figure is drawn from a batch of `--data_root` (default: the cached simulated `small` set,
else a `tiny` set simulated into a temporary folder).
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

from absl import app, flags
from ml_collections import config_flags


def _clock():
  return time.perf_counter(), time.process_time()


def _since(start) -> dict:
  wall, cpu = _clock()
  return {"wall_s": wall - start[0], "cpu_s": cpu - start[1]}


def measure(cfg, *, repeats: int, data_root: str = "") -> dict:
  import jax

  from benchmarks.loop import pick_data_root
  from data_pipelines import pipeline
  from experiments.training import checkpointing, figures, sharding, trainer
  from htt_jax.pretraining import train_step as ts

  model, _, mesh, abstract, init_fn, _ = trainer.build(cfg)
  out = []
  with tempfile.TemporaryDirectory(prefix="htt-events-") as tmp, mesh:
    root, how = pick_data_root(cfg, data_root, tmp)
    data = iter(pipeline.pretrain_dataset(
        root, pairs=cfg.pairs, batch_size=cfg.batch_size, image_size=cfg.model.image_size,
        seed=cfg.seed, process_index=0, process_count=1, worker_count=0, read_threads=1,
        prefetch=1, cache_bytes=0))
    key = jax.random.key(cfg.seed)
    state = jax.block_until_ready(init_fn(key))
    x = ts.flatten_batch(model, next(data))
    recon = figures.TrainingReconstructions(model, abstract.params, sharding.replicated(mesh))
    ckpt = checkpointing.Checkpointer(Path(tmp) / "workdir", keep=2)
    meta = checkpointing.meta_json(cfg)
    try:
      recon._compiled.result()  # compiled ahead of time in the trainer too
      for i in range(repeats):
        t = _clock()
        ckpt.save(i + 1, state, data, meta)
        save_blocking = _since(t)
        t = _clock()
        ckpt.wait()
        save_background = _since(t)
        t = _clock()
        recon.save(Path(tmp) / f"figure_{i}.png", state.params, x, key, i)
        figure_blocking = _since(t)
        t = _clock()
        recon.wait()
        figure_drawing = _since(t)
        out.append({"save_blocking": save_blocking, "save_background": save_background,
                    "figure_blocking": figure_blocking, "figure_drawing": figure_drawing})
    finally:
      ckpt.close()
      recon.close()
  steady = {part: {k: statistics.median(r[part][k] for r in out[1:]) for k in ("wall_s", "cpu_s")}
            for part in out[0]} if len(out) > 1 else None
  return {"data": root, "data_source": how, "state_arrays": len(jax.tree.leaves(abstract)),
          "state_mb": sum(a.size * a.dtype.itemsize for a in jax.tree.leaves(abstract)) / 1e6,
          "repeats": out, "steady": steady}


def _define_flags():
  config_flags.DEFINE_config_file("config", "experiments/configs/htt_cpu.py", "run config whose events are timed",
                                  lock_config=True)
  flags.DEFINE_integer("repeats", 4, "saves and figures timed (the first includes one-time costs)")
  flags.DEFINE_string("data_root", "", "HPT store (default: cached small, else a fresh tiny)")
  flags.DEFINE_bool("json", False, "print only the JSON result")
  flags.DEFINE_string("out", "", "also write the JSON here (atomically)")


def main(_):
  from experiments.runtime import allocator
  from experiments.runtime.files import write_json_atomic

  f = flags.FLAGS
  if f.repeats < 1:
    raise app.UsageError("--repeats must be at least 1")
  res = {"config": config_flags.get_config_filename(f["config"]), "host_allocator": allocator.loaded()}
  res.update(measure(f.config, repeats=f.repeats, data_root=f.data_root))
  if f.out:
    write_json_atomic(f.out, res)
  if f.json:
    print(json.dumps(res, indent=1))
  else:
    for part, v in (res["steady"] or res["repeats"][0]).items():
      print(f"{part}: {v['wall_s']:.3f} s wall, {v['cpu_s']:.3f} CPU-s")


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  _define_flags()
  app.run(main)
