"""The README's "Adding a new sensor", step by step, for a made-up 6x6 pressure pad at 50 Hz.

1. describe the sensor in a small Python file (examples/my_sensor.py) - no library edits;
2. write the recording spec naming each episode's log;
3. ingest with `python -m data_pipelines.ingest --spec ... --out ... --sensor-file ...`;
4. check the dataset (data_pipelines.validate) and get the sensor's spec back from the manifest;
5. adapt a backbone: a new encoder/decoder for the sensor, trained with the MAE loss against
   the frozen trunk;
6. probe: pooled embeddings -> closed-form ridge classifier, accuracy on the test fold.

experiments/probe.py does not exist yet, so step 6 is the simplest honest probe (ridge
regression on mean-pooled embeddings, fitted on train, scored on test), and the backbone's trunk
is freshly initialised rather than pretrained (no exported backbone exists in a unit test).
"""

import pathlib
import subprocess
import sys

import jax
import numpy as np
import optax
import pytest
import yaml

from data_pipelines import hpt_store, pipeline, validate
from htt_jax import model as model_lib
from htt_jax import sensors, train_step

ROOT = pathlib.Path(__file__).resolve().parents[1]
OBJECTS = ("point_probe", "edge", "disc")


@pytest.fixture(autouse=True)
def _restore_registry():
  """Sensors a spec registers stay out of other tests' registry."""
  saved = dict(sensors._REGISTRY)
  yield
  sensors._REGISTRY.clear()
  sensors._REGISTRY.update(saved)


def _pressure_episode(rng, shape: str, seconds=1.6, rate=50.0):
  """(times [N] s on the pad's own clock, pressure [N, 36] kPa): lead-in, press, hold."""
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


def _record(folder: pathlib.Path) -> pathlib.Path:
  """Step 2: raw CSV logs and the recording spec."""
  rng = np.random.default_rng(0)
  episodes = []
  for k in range(24):
    shape = OBJECTS[k % 3]
    times, pressure = _pressure_episode(rng, shape)
    name = f"pad_{k:03d}.csv"
    np.savetxt(folder / name, np.c_[times, pressure], fmt="%.9g", delimiter=",", comments="",
               header=",".join(["t"] + [f"p{r}{c}" for r in range(6) for c in range(6)]))
    episodes.append({"id": f"pad/{k:03d}", "object_name": shape, "object_id": k % 3, "motion": "press",
                     "fold": "test" if k >= 18 else "train",
                     "sensors": {"press6": {"csv": name, "time_offset_s": -5000.0}}})
  spec = {"name": "press6_demo",
          "defaults": {"split": "classification", "reference": {"first_frames": 2},
                       "window_stride_s": 0.2, "window_offset_s": 0.4},
          "episodes": episodes}
  path = folder / "recording.yaml"
  path.write_text(yaml.safe_dump(spec, sort_keys=False))
  return path


def _windows(out, fold):
  ds = pipeline.task_dataset(out, split="classification", fold=fold, sensor="press6", batch_size=256,
                             image_size=None, seed=0, shuffle=False, repeat=False)
  batches = list(ds)
  return (np.concatenate([b["x"] for b in batches]), np.concatenate([b["object_id"] for b in batches]))


def _ridge_accuracy(f_train, y_train, f_test, y_test, lam=1e-2):
  mu, sd = f_train.mean(0), f_train.std(0) + 1e-6
  a, b = (f_train - mu) / sd, (f_test - mu) / sd
  a, b = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
  onehot = np.eye(y_train.max() + 1)[y_train]
  w = np.linalg.solve(a.T @ a + lam * len(a) * np.eye(a.shape[1]), a.T @ onehot)
  return float(np.mean(np.argmax(b @ w, 1) == y_test))


def test_adding_a_made_up_pressure_pad_ends_with_a_probe_score(tmp_path):
  # 1. The sensor file lives in examples/; ingestion runs it, the library is untouched.
  sensor_file = ROOT / "examples" / "my_sensor.py"
  assert "press6" not in sensors.names() or sensors.get("press6").rate_hz == 50.0
  # 2-3. Record and ingest through the command line, exactly as a user would.
  spec = _record(tmp_path)
  out = tmp_path / "press6_ds"
  run = subprocess.run([sys.executable, "-m", "data_pipelines.ingest", "--spec", str(spec), "--out", str(out),
                        "--sensor-file", str(sensor_file), "--quiet"], cwd=ROOT, capture_output=True, text=True)
  assert run.returncode == 0, run.stderr
  assert "dropped as not aligned" in run.stderr
  # 4. The dataset validates, and carries the sensor's spec: register it from the manifest.
  assert [p for p in validate.validate(out) if p.error] == []
  ds = hpt_store.open_dataset(out)
  spec_from_data = ds.sensor_specs["press6"]
  assert (spec_from_data.rate_hz, spec_from_data.frame_shape, spec_from_data.frames_per_window) == (50.0, (36,), 10)
  sensors.register(spec_from_data)
  x_train, y_train = _windows(out, "train")
  x_test, y_test = _windows(out, "test")
  assert x_train.shape[1:] == (10, 36) and len(x_train) == 18 * 6 and len(x_test) == 6 * 6
  # 5. Adapt: new press6 encoder + decoder, MAE loss, trunk frozen (only their grads are applied).
  cfg = model_lib.ModelConfig(dim=48, num_heads=3, mlp_ratio=2.0, taxel_encoder_depth=1, trunk_depth=1,
                              decoder_depth=1, image_size=32)
  htt = model_lib.HTT.create(cfg, ["press6"])
  params = jax.jit(lambda key: htt.init(key))(jax.random.key(0))
  trunk = params["trunk"]
  new = {"encoder": params["encoders"]["press6"], "decoder": params["decoders"]["press6"]}

  def loss_fn(new, x, rng):
    full = {"encoders": {"press6": new["encoder"]}, "decoders": {"press6": new["decoder"]}, "trunk": trunk}
    return train_step.mae_losses(htt, full, {"press6": x}, rng)["press6"]

  tx = optax.adam(3e-3)
  opt = tx.init(new)

  @jax.jit
  def step(new, opt, x, rng):
    loss, grads = jax.value_and_grad(loss_fn)(new, x, rng)
    updates, opt = tx.update(grads, opt, new)
    return optax.apply_updates(new, updates), opt, loss

  eval_loss = jax.jit(loss_fn)
  before = float(eval_loss(new, x_train, jax.random.key(123)))
  for i in range(60):
    new, opt, _ = step(new, opt, x_train, jax.random.key(i))
  after = float(eval_loss(new, x_train, jax.random.key(123)))
  assert after < 0.8 * before, (before, after)
  # 6. Probe: mean-pooled T(E(x)) -> ridge classifier; 3 objects, chance is 1/3.
  adapted = {"encoders": {"press6": new["encoder"]}, "trunk": trunk}
  pooled = np.asarray(jax.jit(lambda x: model_lib.embed(htt, adapted, "press6", x).mean(axis=1))(
      np.concatenate([x_train, x_test])))
  accuracy = _ridge_accuracy(pooled[:len(x_train)], y_train, pooled[len(x_train):], y_test)
  print(f"press6 probe: MAE loss {before:.3f} -> {after:.3f}, ridge top-1 {accuracy:.3f} "
        f"({len(y_test)} test windows)")
  assert accuracy >= 0.8
