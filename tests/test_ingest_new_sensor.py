"""The README's "Adding a new sensor", step by step, for a made-up 6x6 pressure pad at 50 Hz.

The commands are read from the README section itself and run as a user would (each in its own
process), with only the paths substituted and tiny step counts added as flags:
  1. the sensor is described in examples/my_sensor.py - no library edits;
  2. a recording spec names each episode's CSV log: unlabelled `pretrain` presses for the
     adaptation plus labelled `classification` presses of three object shapes;
  3. `python -m data_pipelines.ingest --spec ... --out ... --sensor-file examples/my_sensor.py`;
  4. `python -m data_pipelines.validate DIR`;
  5. `python -m experiments.adapt` against a backbone pretrained for a few steps (htt_tiny);
  6. `python -m experiments.probe ... --mode linear`, whose result.json must score well above
     chance: the shapes press different cells, so a working pipeline separates them.
If the README's commands stop working as written, this test fails.
"""

import json
import math
import os
import pathlib
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest
import yaml

from data_pipelines.store import hpt_store
from htt_jax import sensors
from tests import pretrain_runner
from tests.test_pretrain import RUN as PRETRAIN_RUN  # same program as test_pretrain: one compile

ROOT = pathlib.Path(__file__).resolve().parents[1]
OBJECTS = ("point_probe", "edge", "disc")
LABELLED, UNLABELLED, WINDOWS_PER_EPISODE = 48, 12, 6  # last quarter of the labelled: test fold
ADAPT_STEPS = 30
TINY_FLAGS = {  # step counts only: the README's flags are kept as they are
    "experiments.adapt": ["--steps", str(ADAPT_STEPS), "--batch_size", "16"],
    "experiments.probe": ["--seeds", "1", "--steps", "150"],
}


@pytest.fixture(autouse=True)
def _restore_registry():
  """Sensors registered while reading the outputs stay out of other tests' registry."""
  saved = dict(sensors._REGISTRY)
  yield
  sensors._REGISTRY.clear()
  sensors._REGISTRY.update(saved)


def readme_commands() -> list[list[str]]:
  """The `python -m ...` commands of the README's "Adding a new sensor" section, in order."""
  text = (ROOT / "README.md").read_text()
  section = text.split("## Adding a new sensor", 1)[1].split("\n## ", 1)[0]
  return [shlex.split(c) for c in re.findall(r"(?:^|`)\s*(python -m [^`\n]+)", section, re.M)]


def _pressure_episode(rng, shape: str, seconds=1.6, rate=50.0):
  """(times [N] s on the pad's own clock, pressure [N, 36] kPa): lead-in, press, hold.

  The shape sets which cells carry the load (a spot, a bar, a wide disc); the centre, force and
  per-cell baseline vary per episode, so only the pattern tells the classes apart.
  """
  n = int(seconds * rate)
  t = (np.arange(n) + 0.5) / rate
  yy, xx = np.mgrid[:6, :6].astype(float)
  cy, cx = 2.5 + rng.uniform(-0.7, 0.7, 2)
  if shape == "point_probe":
    kernel = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * 0.6 ** 2))
  elif shape == "edge":
    kernel = np.exp(-((yy - cy) ** 2) / (2 * 0.5 ** 2)) * (np.abs(xx - cx) < 2.6)
  else:
    kernel = 1.0 / (1.0 + np.exp(4 * (np.hypot(yy - cy, xx - cx) - 2.0)))
  kernel = (kernel / kernel.sum()).reshape(-1)
  force = rng.uniform(6, 14) * np.clip((t - 0.2) / 0.3, 0, 1) * (1 + 0.05 * np.sin(2 * np.pi * 3 * t))
  baseline = rng.uniform(0.5, 1.5, 36)  # per-cell offset: what the reference frame removes
  pressure = baseline + 20.0 * force[:, None] * kernel + 0.05 * rng.standard_normal((n, 36))
  times = t + rng.uniform(-0.2, 0.2, n) / rate + 5000.0  # jittered, own clock
  return times, pressure.astype(np.float32)


def record(folder: pathlib.Path) -> pathlib.Path:
  """Step 2: raw CSV logs and the recording spec.

  12 test episodes, not fewer: windows of one episode are alike, so with only a handful of test
  episodes a probe on shape-blind data can land near 80 % by luck (seen with 6).
  """
  rng = np.random.default_rng(0)
  episodes = []
  for k in range(LABELLED + UNLABELLED):
    shape = OBJECTS[k % 3]
    times, pressure = _pressure_episode(rng, shape)
    name = f"pad_{k:03d}.csv"
    np.savetxt(folder / name, np.c_[times, pressure], fmt="%.9g", delimiter=",", comments="",
               header=",".join(["t"] + [f"p{r}{c}" for r in range(6) for c in range(6)]))
    source = {"press6": {"csv": name, "time_offset_s": -5000.0}}
    if k < LABELLED:
      episodes.append({"id": f"pad/{k:03d}", "object_name": shape, "object_id": k % 3, "motion": "press",
                       "fold": "test" if k >= LABELLED * 3 // 4 else "train", "sensors": source})
    else:
      episodes.append({"id": f"pad/{k:03d}", "split": "pretrain", "motion": "press", "sensors": source})
  spec = {"name": "press6_demo",
          "defaults": {"split": "classification", "reference": {"first_frames": 2},
                       "window_stride_s": 0.2, "window_offset_s": 0.4},
          "episodes": episodes}
  path = folder / "recording.yaml"
  path.write_text(yaml.safe_dump(spec, sort_keys=False))
  return path


def as_run(cmd: list[str], paths: dict[str, str]) -> list[str]:
  """A README command with its example paths replaced by `paths` and the tiny step flags added."""
  unknown = [a for a in cmd[3:] if "/" in a and not a.startswith("examples/") and a not in paths]
  assert not unknown, f"README path(s) {unknown} not mapped in the test: {shlex.join(cmd)}"
  return [sys.executable, "-m", cmd[2], *[paths.get(a, a) for a in cmd[3:]], *TINY_FLAGS.get(cmd[2], [])]


@pytest.fixture(scope="module")
def pretrained_backbone(tiny_dataset, tmp_path_factory):
  """A few htt_tiny pretraining steps on the simulator's tiny preset: workdir/backbone."""
  workdir = tmp_path_factory.mktemp("press6_pretrain")
  pretrain_runner.run(pretrain_runner.tiny_args(workdir, tiny_dataset, *PRETRAIN_RUN))
  return workdir / "backbone"


@pytest.mark.slow  # ~2.5 min: pretrains, ingests, adapts and probes (each step has its own tests)
def test_readme_walk_through_for_a_made_up_pressure_pad_ends_with_a_probe_score(pretrained_backbone,
                                                                                  tmp_path):
  commands = readme_commands()
  assert [c[2] for c in commands] == ["data_pipelines.ingest", "data_pipelines.validate",
                                      "experiments.adapt", "experiments.probe"]
  assert (ROOT / "examples" / "my_sensor.py").is_file()  # step 1: the README's sensor file
  paths = {"recording.yaml": str(record(tmp_path)), "data/press6": str(tmp_path / "press6"),
           "runs/htt_cpu/backbone": str(pretrained_backbone),
           "runs/adapt_press6": str(tmp_path / "adapt_press6"),
           "results/probe_press6": str(tmp_path / "probe_press6")}
  env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
  for cmd in commands:
    run = subprocess.run(as_run(cmd, paths), cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, f"{shlex.join(cmd)}\n{run.stdout[-3000:]}\n{run.stderr[-6000:]}"
    if cmd[2] == "data_pipelines.ingest":
      assert "dropped as not aligned" in run.stderr
  # 3-4: the store holds the sensor's spec as my_sensor.py described it.
  spec = hpt_store.open_dataset(paths["data/press6"]).sensor_specs["press6"]
  assert (spec.rate_hz, spec.frame_shape, spec.frames_per_window) == (50.0, (36,), 10)
  # 5: the adapted backbone has a press6 encoder, trained for the steps asked.
  adapted = json.loads((tmp_path / "adapt_press6" / "backbone.json").read_text())
  assert "press6" in [s["name"] for s in adapted["sensors"]]
  curve = json.loads((tmp_path / "adapt_press6" / "adaptation" / "metrics.json").read_text())["curve"]
  assert curve[-1]["step"] == ADAPT_STEPS and math.isfinite(curve[-1]["mae"]), curve
  # 6: the probe's score: a valid top-1 accuracy (%), far above chance (33 %) on 3 learnable shapes.
  result = json.loads((tmp_path / "probe_press6" / "result.json").read_text())
  assert (result["sensor"], result["task"], result["mode"]) == ("press6", "classification", "linear")
  assert (result["data"]["train_windows"], result["data"]["test_windows"]) == (
      LABELLED * 3 // 4 * WINDOWS_PER_EPISODE, LABELLED // 4 * WINDOWS_PER_EPISODE)
  accuracy = result["summary"]["accuracy"]["mean"]
  print(f"press6: adapt MAE {curve[-1]['mae']:.3f} at step {ADAPT_STEPS}, "
        f"linear probe top-1 {accuracy:.1f} % on {result['data']['test_windows']} test windows")
  assert math.isfinite(accuracy) and 0.0 <= accuracy <= 100.0
  assert accuracy >= 80.0
