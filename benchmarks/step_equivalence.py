"""Speed work must not change the step: this tree's step against a git revision's, on one batch.

Usage:
  python -m benchmarks.step_equivalence --rev 11ba887          # tiny config, float32
  python -m benchmarks.step_equivalence --rev HEAD~3 --config experiments/configs/htt_cpu.py

`git archive REV` is unpacked into a temporary folder; the same program then runs there and here
(subprocesses): initialise the state from one seed, run the jitted step once from steps 0
(alpha = 0), a ramp step and a late step (alpha = max), with skip_align_when_off on and off,
and save every parameter and metric. Prints the largest differences as JSON and exits non-zero
if a parameter differs by more than --atol (float32 reassociation gives ~1e-8).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile

import numpy as np

STEPS = (0, 5, 400)


def run_here(config_path: str, out: str) -> None:
  """Runs the step of the package found on sys.path; writes an .npz of params and metrics."""
  import importlib.util

  import jax
  import jax.numpy as jnp

  from experiments.training.model_summary import build_model
  from htt_jax.pretraining import optimizer
  from htt_jax.pretraining import train_step as ts
  from htt_jax.pretraining.synthetic_batch import synthetic_batch

  spec = importlib.util.spec_from_file_location("equivalence_config", config_path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  cfg = mod.get_config()
  model = build_model(cfg)
  tx = optimizer.make_optimizer(cfg.optim, cfg.total_steps)
  batch = jax.tree.map(jnp.asarray, synthetic_batch(model, cfg.batch_size, seed=3))
  arrays = {}
  for skip in (True, False):
    c = cfg.copy_and_resolve_references()
    c.skip_align_when_off = skip
    step_fn = jax.jit(ts.make_train_step(model, tx, c))
    for step in STEPS:
      state = ts.init_state(model, tx, jax.random.key(0))
      state, metrics = step_fn(state.replace(step=jnp.int32(step)), batch, jax.random.key(1))
      tag = f"skip{int(skip)}_step{step}"
      for path, leaf in jax.tree_util.tree_leaves_with_path(state.params):
        arrays[f"{tag}/params{jax.tree_util.keystr(path)}"] = np.asarray(leaf)
      for k, v in metrics.items():
        arrays[f"{tag}/metric/{k}"] = np.asarray(v)
  np.savez(out, **arrays)


def _runner_dir(tmp: str) -> str:
  """A folder holding this file as `step_equivalence_runner`, so both trees run the same code."""
  d = os.path.join(tmp, "runner")
  os.makedirs(d, exist_ok=True)
  with open(__file__) as src, open(os.path.join(d, "step_equivalence_runner.py"), "w") as dst:
    dst.write(src.read())
  return d


def _run(tree: str, runner: str, config: str, out: str) -> None:
  """run_here in a subprocess that imports `htt_jax` from `tree`."""
  env = dict(os.environ, PYTHONPATH=f"{tree}{os.pathsep}{runner}")
  env.setdefault("JAX_PLATFORMS", "cpu")
  code = "import sys, step_equivalence_runner as r; r.run_here(sys.argv[1], sys.argv[2])"
  proc = subprocess.run([sys.executable, "-c", code, os.path.join(tree, config), out], env=env,
                        capture_output=True, text=True, cwd=tree)
  if proc.returncode:
    raise RuntimeError(f"the step in {tree} failed:\n{proc.stderr[-3000:]}")


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--rev", required=True, help="git revision to compare against")
  parser.add_argument("--config", default="experiments/configs/htt_tiny.py",
                      help="config file, relative to the repository root")
  parser.add_argument("--atol", type=float, default=1e-6, help="largest parameter difference allowed")
  args = parser.parse_args(argv)
  here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  with tempfile.TemporaryDirectory(prefix="htt-equivalence-") as tmp:
    old_tree = os.path.join(tmp, "rev")
    os.makedirs(old_tree)
    archive = subprocess.run(["git", "archive", args.rev], cwd=here, capture_output=True, check=True)
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
      tar.extractall(old_tree, filter="data")
    runner = _runner_dir(tmp)
    _run(old_tree, runner, args.config, os.path.join(tmp, "old.npz"))
    _run(here, runner, args.config, os.path.join(tmp, "new.npz"))
    old, new = np.load(os.path.join(tmp, "old.npz")), np.load(os.path.join(tmp, "new.npz"))
    if set(old.files) != set(new.files):
      raise SystemExit(f"parameter/metric names differ: {sorted(set(old.files) ^ set(new.files))[:10]}")
    worst = {}
    for name in old.files:
      tag, rest = name.split("/", 1)
      d = float(np.max(np.abs(old[name].astype(np.float64) - new[name].astype(np.float64))))
      key = f"{tag}/{'params' if rest.startswith('params') else 'metrics'}"
      worst[key] = max(worst.get(key, 0.0), d)
  print(json.dumps({"rev": args.rev, "config": args.config, "max_abs_diff": worst}, indent=1))
  bad = {k: v for k, v in worst.items() if k.endswith("params") and v > args.atol}
  return 1 if bad else 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  sys.exit(main())
