"""The closed-loop environment (data_pipelines.envs): physics, determinism, experts, sensors, demos."""

import dataclasses
import math

import numpy as np
import pytest

from data_pipelines import envs
from data_pipelines.envs import baselines, demos, fingertips, grasp, gripper, rollout
from data_pipelines.sim import contact as sim_contact
from data_pipelines.sim import optical as sim_optical
from data_pipelines.sim import taxel as sim_taxel


def _grip_action(grip_n):
  return 2 * np.sqrt(np.asarray(grip_n) / gripper.GRIP_MAX_N) - 1


def _hold_rod(grip_factors, seeds, steps=30):
  """Align's rod held still while the grip goes to factor * m g / (mu_0 + mu_1); final info, threshold."""
  env = envs.make("align", len(seeds), render=False)
  env.reset(np.asarray(seeds))
  p = env.privileged()
  threshold = p["mass_kg"] * gripper.G / p["friction"].sum(1)
  actions = env.expert_actions()
  actions[:, 0] = _grip_action(np.asarray(grip_factors) * threshold)
  actions[:, 2] = 0.0  # keep the wrist where it is (the rod stays above the hole)
  for _ in range(steps):
    _, done, info = env.step(actions)
  return env, info, threshold


def test_held_object_slips_below_mu_n_and_holds_above():
  """Gross slip once m g > (mu_0 + mu_1) N; a grip above it by the static/kinetic margin holds.

  Between mu_k N and mu_s N the brush model's answer depends on how much of the patch rim already
  slides (it is held at the kinetic limit), so the two grips straddle that band.
  """
  seeds = np.arange(6)
  factors = np.array([0.95, 0.95, 0.95, 1.3, 1.3, 1.3])
  _, info, _ = _hold_rod(factors, np.concatenate([seeds[:3], seeds[:3]]))
  assert list(info["outcome"][:3]) == ["slip"] * 3
  assert list(info["outcome"][3:]) == ["running"] * 3, info["max_slide_mm"]
  assert (info["max_slide_mm"][3:] < 0.5).all()


def test_incipient_slip_starts_at_the_low_pressure_rim():
  """Under a load near the limit part of each patch slides (not all of it), and it is the rim."""
  env, info, _ = _hold_rod([1.35] * 3, [0, 1, 2], steps=10)
  assert (info["outcome"] == "running").all()
  for finger in (0, 1):
    fraction = info["slip_fraction"][:, finger]
    assert ((fraction > 0.05) & (fraction < 0.95)).all(), fraction
    c = env.contact(finger)
    for e in range(3):
      p, slipping = c["pressure"][e], c["slipping"][e]
      assert p[slipping].mean() < 0.6 * p[(p > 0) & ~slipping].mean()
  _, firm, _ = _hold_rod([4.0] * 3, [0, 1, 2], steps=10)
  assert (firm["slip_fraction"] < 0.5 * info["slip_fraction"]).all()


def test_lift_with_a_fixed_grip_slips_below_the_holding_force_and_crushes_above_the_crush_force():
  env = envs.make("lift", 6, render=False)
  seeds = np.array([0, 1, 0, 1, 0, 1])
  env.reset(seeds)
  p = env.privileged()
  grip = p["holding_n"] * np.array([0.9, 0.9, 1.3, 1.3, 0, 0]) + p["crush_n"] * np.array([0, 0, 0, 0, 1.1, 1.1])
  up = np.clip(np.arange(env.spec.max_steps) * 0.75 - 4.0, 0.0, 40.0)  # close, then 15 mm/s
  for t in range(env.spec.max_steps):
    a = np.stack([_grip_action(grip), np.full(6, 2 * up[t] / 60 - 1), np.zeros(6)], -1).astype(np.float32)
    _, done, info = env.step(a)
    if done.all():
      break
  assert list(info["outcome"]) == ["slip", "slip", "success", "success", "crush", "crush"]
  assert (info["peak_grip_n"][4:] > p["crush_n"][4:]).all() and (info["peak_grip_n"][2:4] < p["crush_n"][2:4]).all()


@pytest.mark.parametrize("task", envs.TASKS)
def test_expert_solves_the_task(task):
  result = rollout.run_episodes(task, np.arange(20), rollout.expert, num_envs=20)
  assert result["success_rate"] >= 0.95, result["counts"]


def test_a_blind_open_loop_controller_fails_often():
  for task, at_most in (("lift", 0.6), ("align", 0.4)):
    sequence = baselines.mean_expert_actions(task, demos.demo_seeds(0, 10))
    result = rollout.run_episodes(task, np.arange(16), baselines.OpenLoop(sequence), num_envs=16)
    assert result["success_rate"] <= at_most, (task, result["counts"])


def _rollout(task, seeds, steps, fingertip_names=envs.DEFAULT_FINGERTIPS, actions=None):
  """(env, [obs with the step's float64 diagnostics under "info"], actions taken, last info)."""
  env = envs.make(task, len(seeds), fingertips=fingertip_names)
  trajectory = [env.reset(np.asarray(seeds))]
  taken = []
  for t in range(steps):
    a = env.expert_actions() if actions is None else actions[t]
    taken.append(a)
    obs, done, info = env.step(a)
    trajectory.append(dict(obs, info=info))
  return env, trajectory, taken, info


def _same(a, b, i, j):
  out = np.array_equal(a["qpos"][i], b["qpos"][j]) and np.array_equal(a["wrench"][i], b["wrench"][j])
  for key in ("tactile", "reference"):
    out = out and all(np.array_equal(x[i], y[j]) for x, y in zip(a[key], b[key]))
  if "info" in a:  # the physics' own float64 numbers, which float32 observations would round away
    out = out and all(np.array_equal(a["info"][k][i], b["info"][k][j]) for k in a["info"])
  return out


def test_determinism_batch_independence_and_cut_replay():
  """Same seeds, same rollouts; an episode alone equals itself inside a batch; an episode cut
  after k steps and rerun from its seed with the same actions is identical up to the cut."""
  seeds = [4, 11, 7]
  env, batch, actions, info = _rollout("lift", seeds, 8)
  assert info["grip_n"].max() > 0  # the fingers touched: Taxim rendered contact frames
  _, again, _, _ = _rollout("lift", seeds, 8)
  assert all(_same(a, b, i, i) for a, b in zip(batch, again) for i in range(3))
  _, alone, _, _ = _rollout("lift", [11], 8, actions=[a[1:2] for a in actions])
  assert all(_same(b, a, 1, 0) for a, b in zip(alone, batch))
  _, cut, _, _ = _rollout("lift", seeds, 5, actions=actions[:5])
  assert all(_same(a, b, i, i) for a, b in zip(cut, batch[:6]) for i in range(3))
  # Observations are what htt_jax.encode takes, in the store's shapes and dtypes.
  from htt_jax import sensors
  from htt_jax.encode import check_window
  obs = batch[-1]
  assert obs["qpos"].shape == (3, env.qpos_dim) and obs["wrench"].shape == (3, 2, 6)
  for name, window, ref, shape in zip(env.spec.fingertips, obs["tactile"], obs["reference"], env.spec.window_shapes):
    spec = sensors.get(name)
    assert window.shape == (3,) + shape and shape[0] == spec.frames_per_window
    assert ref.shape == (3,) + shape[1:] and window.dtype == ref.dtype
    check_window(spec, window, 64)


def test_the_held_out_gelsight_works_as_a_fingertip_and_sees_the_rod():
  env, trajectory, _, info = _rollout("align", [0, 1], 2, fingertip_names=("gelsight", "tac02"))
  assert env.substeps == 10  # TAC-02's 200 Hz sets the physics rate
  obs = trajectory[-1]
  assert obs["tactile"][0].shape == (2, 4, 72, 96, 3) and obs["tactile"][1].shape == (2, 40, 75)
  diff = np.abs(obs["tactile"][0][:, -1].astype(int) - obs["reference"][0].astype(int)).mean(axis=(1, 2, 3))
  assert (diff > 2.0).all(), diff  # the rod's contact line shows against the contact-free frame
  assert (info["outcome"] == "running").all()


def test_done_episodes_stay_frozen():
  env = envs.make("align", 3, render=False)
  env.reset(np.arange(3))
  a = env.expert_actions()
  a[0, 0] = -1.0  # episode 0 lets go of the rod
  obs, done, info = env.step(a)
  for _ in range(3):
    obs, done, info = env.step(a)
  assert done[0] and info["outcome"][0] == "drop"  # told to open in the air: it slid out
  frozen = obs["qpos"][0].copy()
  for _ in range(3):
    obs, done, info = env.step(np.random.default_rng(0).uniform(-1, 1, (3, 3)).astype(np.float32))
  assert done[0] and info["outcome"][0] == "drop" and np.array_equal(obs["qpos"][0], frozen)


def test_bad_inputs_are_named():
  with pytest.raises(ValueError, match="juggle.*lift"):
    envs.make("juggle", 2)
  with pytest.raises(ValueError, match="nosuch"):
    envs.make("lift", 2, fingertips=("gsmini", "nosuch"))
  env = envs.make("align", 2, render=False)
  with pytest.raises(RuntimeError, match="reset"):
    env.step(np.zeros((2, 3), np.float32))
  with pytest.raises(ValueError, match="seeds"):
    env.reset([1, 2, 3])
  env.reset([1, 2])
  with pytest.raises(ValueError, match=r"action_dim=3.*\(2, 2\)"):
    env.step(np.zeros((2, 2), np.float32))
  with pytest.raises(ValueError, match="finite"):
    env.step(np.full((2, 3), np.nan, np.float32))
  spec = env.spec
  assert spec.task == "align" and spec.action_dim == 3 and spec.qpos_dim == 3 and spec.control_hz == 20
  assert "3 deg" in spec.success and spec.max_steps == 80


def test_loop_renderers_are_the_datasets_sensor_models():
  """Same inputs, same rng: the loop's optical frame equals sim.optical's bit for bit; the taxel
  stream (noise off) equals sim.taxel.render; the brush, depth and wrench match sim.contact."""
  rng = np.random.default_rng(0)
  model = sim_optical.MODELS["gsmini"]
  loop = fingertips.LoopRenderer(model, (72, 96))
  x, y = sim_contact.grid((72, 96), model.width_mm, model.height_mm)
  hm = (0.02 * (x ** 2 + y ** 2) - 0.3)[None].astype(np.float32)  # a sphere pressed 0.3 mm in
  shift = rng.normal(0, 0.05, (1, 72, 96, 2)).astype(np.float32)
  ours = loop.render_each(hm, shift, np.array([True]), [np.random.default_rng(5)])
  theirs = sim_optical.OpticalRenderer(model, (72, 96)).render(hm, shift, np.random.default_rng(5))
  assert np.array_equal(ours, theirs)
  free = loop.render_each(hm + 1.0, shift, np.array([False]), [np.random.default_rng(5)])
  assert np.array_equal(free, sim_optical.OpticalRenderer(model, (72, 96)).render(hm + 1.0, shift,
                                                                                    np.random.default_rng(5)))

  quiet = dataclasses.replace(sim_taxel.XELA, noise_std=0.0, drift_std=0.0, thermal_drift=0.0, quantum=0.0)
  tip = fingertips.Fingertip("xela")
  tip.stream.model = quiet
  cells = np.arange(0, tip.cells, 7)
  pressure = rng.uniform(0, 0.05, (20, len(cells)))
  traction = rng.normal(0, 0.01, (20, len(cells), 2))
  state, _ = tip.stream.start([np.random.default_rng(1)])
  response = tip.stream.response(pressure, traction, cells)[None]
  streamed = np.concatenate([tip.stream.frames(state, np.array([0]), response[:, i:i + 5], [np.random.default_rng(i)])
                             for i in range(0, 20, 5)], axis=1)[0]
  cell_xy = np.stack([tip.cell_x, tip.cell_y], -1)[cells]
  batch = sim_taxel.render(quiet, pressure.astype(np.float32), traction.astype(np.float32), cell_xy,
                           tip.pad.cell_area, np.random.default_rng(1))
  np.testing.assert_allclose(streamed, batch, rtol=1e-4, atol=0.05)

  sx, sy = rng.normal(0, 0.05, (2, 40, 3))
  pressure = np.where(rng.random((40, 3)) < 0.8, rng.uniform(0, 0.1, (40, 3)), 0.0)
  slipping = rng.random((40, 3)) < 0.3
  brush = sim_contact.Brush((40, 3), 1.0, 1.0, 0.8)
  brush._sx, brush._sy, brush.slipping = sx.astype(np.float32), sy.astype(np.float32), slipping.copy()
  dx, dy = rng.normal(0, 0.05, (2, 40, 3))
  brush.step_xy(pressure.astype(np.float32), dx.astype(np.float32), dy.astype(np.float32))
  tx, ty, slip = grasp.brush_step(sx, sy, slipping, pressure, (pressure > 0).astype(float), dx, dy, 0.8)
  np.testing.assert_allclose(np.stack([tx, ty]), np.stack(brush.stretch_xy), atol=1e-6)
  assert (slip == brush.slipping).mean() > 0.97

  gap = np.stack([rng.uniform(0, 0.5, 300), rng.uniform(0, 0.2, 300)], 1)
  force = np.array([[2.0, 0.7]])
  depth = grasp.depths_for_force(grasp.sort_gaps(gap), force, np.array([0.8, 0.5]), 0.16)
  for e in range(2):
    exact = sim_contact.normal_force(gap[:, e].reshape(15, 20), depth[0, e], 0.8 if e == 0 else 0.5, 0.16)
    assert math.isclose(float(exact), force[0, e], rel_tol=1e-6)  # sim.contact sums in float32
  x, y = rng.normal(0, 5, (2, 40))
  qx, qy = rng.normal(0, 0.01, (2, 40, 3))
  ours = grasp.wrench(pressure, qx, qy, x[:, None], y[:, None], 0.16)
  theirs = sim_contact.wrench(pressure.T[:, :, None], np.stack([qx.T, qy.T], -1)[:, :, None], x[:, None],
                              y[:, None], 0.16)
  np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-9)


def test_demos_record_save_load_roundtrip_and_corrupt_file(tmp_path):
  recorded = envs.record_demos("align", 2, seed=3, num_envs=2)
  assert len(recorded) == 2 and all(d["outcome"] == "success" for d in recorded)
  d = recorded[0]
  t = len(d["actions"])
  assert d["qpos"].shape == (t, 3) and d["wrench"].shape == (t, 2, 6) and d["actions"].shape == (t, 3)
  assert d["tactile"][0].shape == (t, 4, 72, 96, 3) and d["tactile"][1].shape == (t, 20, 48)
  assert d["reference"][0].shape == (72, 96, 3)
  # The recorded windows are the observations the expert saw: replay the episode and compare.
  env = envs.make("align", 1)
  obs = env.reset([d["seed"]])
  for step in (0, 1):
    assert np.array_equal(obs["tactile"][0][0], d["tactile"][0][step])
    assert np.array_equal(obs["tactile"][1][0], d["tactile"][1][step])
    assert np.array_equal(obs["qpos"][0], d["qpos"][step])
    obs, _, _ = env.step(d["actions"][step][None])
  path = envs.save_demos(tmp_path / "align.npz", recorded)
  assert [p.name for p in tmp_path.iterdir()] == ["align.npz"]  # no temporary sibling left
  loaded = envs.load_demos(path)
  for a, b in zip(recorded, loaded):
    for key in ("qpos", "wrench", "actions"):
      assert np.array_equal(a[key], b[key])
    for key in ("tactile", "reference"):
      assert all(np.array_equal(x, y) for x, y in zip(a[key], b[key]))
    assert (a["seed"], a["outcome"], a["task"]) == (b["seed"], b["outcome"], b["task"])
  assert envs.record_demos("align", 1, seed=3, num_envs=2)[0]["seed"] == d["seed"]  # deterministic
  data = bytearray(path.read_bytes())
  data[len(data) // 2: len(data) // 2 + 64] = bytes(64)
  broken = tmp_path / "broken.npz"
  broken.write_bytes(bytes(data))
  with pytest.raises(demos.DemoFileError, match="broken.npz"):
    envs.load_demos(broken)
  truncated = tmp_path / "truncated.npz"
  truncated.write_bytes(path.read_bytes()[:1000])
  with pytest.raises(demos.DemoFileError, match="truncated.npz"):
    envs.load_demos(truncated)


_KILLED_CHILD = """
import hashlib, sys, time
import numpy as np
from data_pipelines import envs
env = envs.make("align", 1, render=False)
obs = env.reset(np.array([int(sys.argv[1])]))
with open(sys.argv[2], "w") as log:
  for step in range(env.spec.max_steps):
    obs, done, info = env.step(env.expert_actions())
    log.write(hashlib.sha256(obs["qpos"].tobytes() + obs["wrench"].tobytes()).hexdigest() + "\\n")
    log.flush()
    if step >= 5:
      time.sleep(0.5)  # the parent kills the process here, mid-episode
"""


def test_an_episode_cut_by_a_kill_reruns_identically_from_its_seed(tmp_path):
  """A process stepping an episode is SIGKILLed mid-episode; the episode rerun from its seed
  gives the same observations at every step the killed process reached."""
  import hashlib
  import os
  import signal
  import subprocess
  import sys
  import time

  log = tmp_path / "steps.txt"
  child = subprocess.Popen([sys.executable, "-c", _KILLED_CHILD, "23", str(log)], cwd=os.getcwd())
  deadline = time.time() + 120
  while time.time() < deadline and (not log.exists() or len(log.read_text().splitlines()) < 7):
    assert child.poll() is None, "the child ended before it was killed"
    time.sleep(0.1)
  child.send_signal(signal.SIGKILL)
  child.wait()
  assert child.returncode == -signal.SIGKILL
  seen = log.read_text().splitlines()
  assert 7 <= len(seen) < envs.make("align", 1, render=False).spec.max_steps
  env = envs.make("align", 1, render=False)
  env.reset(np.array([23]))
  again = []
  for _ in seen:
    obs, _, _ = env.step(env.expert_actions())
    again.append(hashlib.sha256(obs["qpos"].tobytes() + obs["wrench"].tobytes()).hexdigest())
  assert again == seen
