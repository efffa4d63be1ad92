"""Test-wide settings: CPU, float32, and a persistent XLA compilation cache.

The cache lives in the checkout's .cache/ (git-ignored) and is shared with the subprocesses
that end-to-end tests start (through JAX_COMPILATION_CACHE_DIR), so identical steps compile once.
"""

import os
import pathlib

_CACHE = pathlib.Path(__file__).resolve().parents[1] / ".cache" / "jax_compilation"
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")

import jax  # noqa: E402  (after the environment above)

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


import pytest  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
  """The simulator's `tiny` preset, generated once per test session."""
  from data_pipelines.sim import simulator
  return simulator.generate(tmp_path_factory.mktemp("hpt") / "tiny", preset="tiny", seed=0,
                            workers=2, progress=False)
