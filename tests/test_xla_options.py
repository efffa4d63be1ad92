"""The XLA:CPU options on by default: how they are set, and that they keep the step's numbers."""

import os
import subprocess
import sys

import pytest

from benchmarks import xla_options as sweep
from experiments.runtime import xla_options
from tests.conftest import REPO


def test_defaults_are_added_unless_given_or_turned_off(monkeypatch):
  options = ("--xla_cpu_a=true", "--xla_cpu_b=1")
  assert xla_options.merged("", options) == "--xla_cpu_a=true --xla_cpu_b=1"
  # A flag the user already gives keeps the user's value; other flags stay as they are.
  assert xla_options.merged("--xla_cpu_a=false --xla_force_host_platform_device_count=4", options) == (
      "--xla_cpu_a=false --xla_force_host_platform_device_count=4 --xla_cpu_b=1")
  assert xla_options.merged(xla_options.merged("", options), options) == xla_options.merged("", options)

  monkeypatch.setattr(xla_options, "DEFAULT", options)
  monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_b=2")
  monkeypatch.setenv(xla_options.ENV, "none")
  xla_options.use_defaults()
  assert os.environ["XLA_FLAGS"] == "--xla_cpu_b=2"
  monkeypatch.delenv(xla_options.ENV)
  xla_options.use_defaults()
  assert os.environ["XLA_FLAGS"] == "--xla_cpu_b=2 --xla_cpu_a=true"
  monkeypatch.setenv(xla_options.ENV, "fast")
  with pytest.raises(SystemExit, match="HTT_XLA_OPTIONS='fast'"):
    xla_options.use_defaults()


def test_the_entry_points_call_sets_the_options_before_jax_starts():
  code = ("import os; from experiments.runtime import allocator, xla_options; "
          "xla_options.DEFAULT = ('--xla_cpu_enable_fast_math=false',); allocator.use_tcmalloc(); "
          "import jax; jax.numpy.zeros(1); print(os.environ['XLA_FLAGS'])")
  env = dict(os.environ, HTT_ALLOCATOR="system", XLA_FLAGS="", PYTHONPATH=str(REPO))
  env.pop(xla_options.ENV, None)
  proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
  assert proc.returncode == 0, proc.stderr[-2000:]
  assert proc.stdout.strip().splitlines()[-1] == "--xla_cpu_enable_fast_math=false"


def test_the_loss_comparison():
  assert sweep.max_relative_difference([1.0, 2.0], [1.0, 2.0 * (1 + 3e-6)]) == pytest.approx(3e-6)
  with pytest.raises(ValueError):
    sweep.max_relative_difference([1.0], [1.0, 2.0])


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("option", xla_options.DEFAULT or [pytest.param("", marks=pytest.mark.skip(
    reason="no XLA option is on by default"))])
def test_an_option_on_by_default_keeps_50_cpu_default_steps_within_1e_5(option):
  """Losses of 50 steps of the CPU default (both phases: from 25 steps before alpha > 0) with
  XLA's defaults and with the option alone; every step within 1e-5 relative."""
  config = str(REPO / "experiments" / "configs" / "htt_cpu.py")
  reference = sweep.losses_in_subprocess(config, 50, "")
  with_option = sweep.losses_in_subprocess(config, 50, option)
  assert len(reference) == 50
  assert sweep.max_relative_difference(reference, with_option) <= sweep.NUMERICS_RTOL
