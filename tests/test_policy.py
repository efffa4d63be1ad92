"""The tactile policies (experiments.policy): shapes per condition, ACT's temporal ensembling against
a hand-computed example, a short overfit on a few demonstrations, determinism, and clear errors."""

from __future__ import annotations

import dataclasses
import types

import jax
import numpy as np
import pytest

from experiments.configs import htt_tiny
from experiments.policy import data as policy_data
from experiments.policy.act import ACT, PolicyConfig
from experiments.policy.data import PolicyError
from experiments.policy.rollout import TemporalEnsemble, ensemble_weights, run_episodes
from experiments.policy.train import TrainConfig, l1_chunk_loss, predictor, train_policy
from htt_jax.backbone import export_backbone
from htt_jax.model.htt import HTT, ModelConfig

OPTICAL_FRAME = (24, 32, 3)  # a small raw optical frame: the embedder resizes it to the backbone's input
SMALL = PolicyConfig(chunk=4, dim=32, num_heads=2, encoder_depth=1, decoder_depth=1, mlp_ratio=2.0)
A = 3  # action dimensions, as the envs' gripper
STEPS = 16  # frames per synthetic demonstration (one batch bucket of the embedding functions)
FAST = TrainConfig(steps=300, batch_size=32, lr=2e-3, warmup_steps=20, log_every=50)


def tiny_backbone(out_dir, sensors=("gsmini", "xela"), seed=0):
  """A freshly initialised htt_tiny backbone (dim 48, 32 px) with made-up normalisation statistics."""
  cfg = htt_tiny.get_config()
  model = HTT.create(ModelConfig.from_config(cfg.model), sensors, ())
  params = jax.jit(lambda k: model.init(k, with_heads=False))(jax.random.key(seed))
  stats = {s: (np.zeros(model.spec(s).channels, np.float32), np.full(model.spec(s).channels, 20.0, np.float32))
           for s in sensors}
  export_backbone(out_dir, model, params, stats, {"made_by": "tests/test_policy.py"})
  return out_dir


@pytest.fixture(scope="module")
def backbone_dir(tmp_path_factory):
  return tiny_backbone(tmp_path_factory.mktemp("policy") / "backbone")


def synthetic_demos(num=3, steps=STEPS, seed=0):
  """Demonstrations in the envs' format (qpos [T, 3], 3 actions) whose actions follow qpos, so a
  policy that sees the observations can reproduce them."""
  rng = np.random.default_rng(seed)
  demos = []
  for i in range(num):
    t = np.arange(steps, dtype=np.float32)
    phase = rng.uniform(0, np.pi)
    qpos = np.stack([np.sin(0.2 * t + phase), np.cos(0.2 * t + phase), t / steps], axis=1).astype(np.float32)
    wrench = rng.normal(size=(steps, 2, 6)).astype(np.float32)
    optical = rng.integers(0, 255, size=(steps, 4) + OPTICAL_FRAME, dtype=np.uint8)
    taxel = rng.normal(size=(steps, 20, 48)).astype(np.float32)
    actions = np.stack([0.8 * np.sin(0.2 * t + phase + 0.3), 0.5 * qpos[:, 2], -0.3 * qpos[:, 1]],
                       axis=1).astype(np.float32)
    demos.append({"qpos": qpos, "wrench": wrench, "tactile": (optical, taxel),
                  "reference": (np.zeros(OPTICAL_FRAME, np.uint8), np.zeros(48, np.float32)),
                  "actions": actions, "outcome": "success", "seed": i})
  return demos


# --- the model -------------------------------------------------------------------------------

@pytest.mark.parametrize("condition", ["qpos", "wrench", "htt", "random", "htt/tokens", "htt/pooled"])
def test_policy_output_shapes_for_each_condition(condition, backbone_dir):
  demo = policy_data.demo_observations(synthetic_demos(num=1))
  cond, _, reduce = condition.partition("/")
  reduce = reduce or "spatial"
  embedder = (policy_data.make_embedder(cond, backbone_dir, ("gsmini", "xela"), reduce=reduce)
              if cond in policy_data.EMBEDDING_CONDITIONS else None)
  features = policy_data.observation_features(demo, cond, embedder)
  assert features["qpos"].shape == (STEPS, 3)
  assert ("wrench" in features) == (cond == "wrench")
  assert ("tactile" in features) == (cond in policy_data.EMBEDDING_CONDITIONS)
  if cond in policy_data.EMBEDDING_CONDITIONS:
    # htt_tiny: 32 px optical input = 2 tubelets x 2 x 2 patches; xela: 20 frames / 4 = 5 time tokens; D = 48.
    want = {"tokens": [(STEPS, 8, 48), (STEPS, 5, 48)], "spatial": [(STEPS, 4, 48), (STEPS, 1, 48)],
            "pooled": [(STEPS, 1, 48), (STEPS, 1, 48)]}[reduce]
    assert [t.shape for t in features["tactile"]] == want
  if reduce != "tokens" and embedder is not None:
    tokens = dataclasses.replace(embedder, reduce="tokens").embed(demo["tactile"], demo["reference"])
    optical, taxel = features["tactile"]
    np.testing.assert_allclose(taxel[:, 0], tokens[1].mean(axis=1), rtol=1e-5, atol=1e-6)
    if reduce == "spatial":  # tubelet 0 holds tokens 0..3 (row-major patches), tubelet 1 tokens 4..7
      np.testing.assert_allclose(optical, (tokens[0][:, :4] + tokens[0][:, 4:]) / 2, rtol=1e-5, atol=1e-6)
    else:
      np.testing.assert_allclose(optical[:, 0], tokens[0].mean(axis=1), rtol=1e-5, atol=1e-6)
  model = ACT(action_dim=A, config=SMALL)
  params = jax.eval_shape(model.init, jax.random.key(0), features)["params"]
  out = jax.eval_shape(lambda p, f: model.apply({"params": p}, f), params, features)
  assert out.shape == (STEPS, SMALL.chunk, A)
  if "tactile" in features:  # one learned embedding per tactile token
    assert [params[f"tactile{f}_pos"].shape[0] for f in range(2)] == [t.shape[1] for t in features["tactile"]]
  groups = 1 + 2 * ("wrench" in features) + 2 * ("tactile" in features)  # qpos, a wrench / tactile per fingertip
  assert params["group_embed"].shape == (groups, SMALL.dim)


def test_random_condition_has_the_backbone_architecture_and_fresh_weights(backbone_dir):
  htt = policy_data.make_embedder("htt", backbone_dir, ("gsmini", "xela"))
  rnd = policy_data.make_embedder("random", backbone_dir, ("gsmini", "xela"))
  again = policy_data.make_embedder("random", backbone_dir, ("gsmini", "xela"))
  shapes = lambda e: jax.tree.map(np.shape, e.params)
  assert shapes(htt) == shapes(rnd) and htt.model.config == rnd.model.config
  diff = jax.tree.leaves(jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()),
                                      htt.params["trunk"], rnd.params["trunk"]))
  assert max(diff) > 0  # not the pretrained weights ...
  jax.tree.map(np.testing.assert_array_equal, rnd.params, again.params)  # ... but the same every time


# --- training targets and loss -----------------------------------------------------------------

def test_action_chunks_pad_and_mask_the_episode_end():
  actions = np.arange(10, dtype=np.float32).reshape(5, 2)
  targets, mask = policy_data.action_chunks(actions, 3)
  np.testing.assert_array_equal(targets[1], actions[1:4])
  np.testing.assert_array_equal(targets[4, 0], actions[4])
  np.testing.assert_array_equal(mask[3], [True, True, False])
  np.testing.assert_array_equal(mask[4], [True, False, False])
  np.testing.assert_array_equal(targets[4, 1:], 0)


def test_l1_loss_ignores_padding():
  target = np.ones((2, 3, 2), np.float32)
  mask = np.array([[1, 1, 0], [1, 0, 0]], np.float32)
  pred = target.copy()
  pred[0, 2] = 100.0  # padded entries: anything
  pred[1, 1:] = -50.0
  assert float(l1_chunk_loss(pred, target, mask)) == 0.0
  pred[1, 0] = 3.0  # one real entry off by 2 in both action dims: mean over 3 x 2 real entries
  assert float(l1_chunk_loss(pred, target, mask)) == pytest.approx(4.0 / 6)


# --- temporal ensembling -----------------------------------------------------------------------

def test_ensemble_weights_are_acts_exponential_weights():
  w = ensemble_weights(3, 0.5)
  raw = np.array([1.0, np.exp(-0.5), np.exp(-1.0)])
  np.testing.assert_allclose(w, raw / raw.sum(), rtol=1e-6)


def test_temporal_ensemble_averages_the_predictions_for_the_current_step_by_hand():
  """K = 3, m = 0.5, one environment, one action dimension; chunk c_t predicts
  [10 t + 0, 10 t + 1, 10 t + 2] for steps t, t + 1, t + 2."""
  ens = TemporalEnsemble(num_envs=1, chunk=3, action_dim=1, m=0.5)
  chunk = lambda t: np.array([[[10 * t + 0.0], [10 * t + 1.0], [10 * t + 2.0]]])
  ens.add(chunk(0))
  assert ens.action()[0, 0] == pytest.approx(0.0)  # only c0[0]
  ens.add(chunk(1))
  # step 1: c0[1] = 1 (oldest, weight 1) and c1[0] = 10 (weight e^-0.5)
  w0, w1 = 1.0, np.exp(-0.5)
  assert ens.action()[0, 0] == pytest.approx((w0 * 1 + w1 * 10) / (w0 + w1), rel=1e-6)
  ens.add(chunk(2))
  # step 2: c0[2] = 2 (oldest), c1[1] = 11, c2[0] = 20 (newest, weight e^-1)
  w = np.array([1.0, np.exp(-0.5), np.exp(-1.0)])
  assert ens.action()[0, 0] == pytest.approx(w @ [2, 11, 20] / w.sum(), rel=1e-6)
  ens.add(chunk(3))
  # step 3: c0 has run out; c1[2] = 12, c2[1] = 21, c3[0] = 30
  assert ens.action()[0, 0] == pytest.approx(w @ [12, 21, 30] / w.sum(), rel=1e-6)


def test_temporal_ensemble_keeps_environments_apart():
  ens = TemporalEnsemble(num_envs=2, chunk=2, action_dim=1, m=0.0)
  ens.add(np.array([[[1.0], [2.0]], [[5.0], [6.0]]]))
  ens.add(np.array([[[3.0], [4.0]], [[7.0], [8.0]]]))
  np.testing.assert_allclose(ens.action()[:, 0], [(2 + 3) / 2, (6 + 7) / 2])


class ScriptedEnv:
  """A stand-in environment: env i ends after i + 2 steps, "success" for even i, "slip" for odd i,
  and afterwards reports done=False / "running" again (run_episodes must keep the first outcome)."""

  def __init__(self, n):
    self.n, self.t, self.actions = n, 0, []
    self.spec = types.SimpleNamespace(action_dim=2, max_steps=6)

  def _obs(self):
    rng = np.random.default_rng(self.t)
    return {"qpos": np.full((self.n, 3), self.t, np.float32), "wrench": rng.normal(size=(self.n, 2, 6)),
            "tactile": (rng.integers(0, 255, (self.n, 4) + OPTICAL_FRAME, dtype=np.uint8),
                        rng.normal(size=(self.n, 20, 48)).astype(np.float32)),
            "reference": (np.zeros((self.n,) + OPTICAL_FRAME, np.uint8), np.zeros((self.n, 48), np.float32))}

  def reset(self, seeds):
    assert len(seeds) == self.n
    self.t = 0
    return self._obs()

  def step(self, actions):
    self.actions.append(actions)
    self.t += 1
    done = np.arange(self.n) + 2 == self.t
    outcome = np.where(done, np.where(np.arange(self.n) % 2 == 0, "success", "slip"), "running")
    return self._obs(), done, {"outcome": outcome}


def test_rollouts_keep_each_environments_first_outcome_and_execute_the_ensembled_action():
  env = ScriptedEnv(3)
  chunks = iter(np.linspace(-2, 2, 6 * 3 * 3 * 2).reshape(6, 3, 3, 2).astype(np.float32))
  ens = TemporalEnsemble(3, 3, 2, 0.5)

  def policy(features):
    assert features["qpos"].shape == (3, 3)
    chunk = next(chunks)
    ens.add(chunk)
    return chunk

  episodes = run_episodes(env, [7, 8, 9], policy, lambda obs: {"qpos": obs["qpos"]}, ensemble_m=0.5, chunk=3,
                          record=True)
  np.testing.assert_array_equal(episodes.outcome, ["success", "slip", "success"])
  np.testing.assert_array_equal(episodes.length, [2, 3, 4])
  assert len(env.actions) == 4  # stops once every environment is done
  np.testing.assert_array_equal(env.actions[-1], np.clip(ens.action(), -1, 1))
  assert episodes.trace["qpos"].shape == (3, 4, 3) and episodes.trace["thumb1"].shape == (3, 4, 48)
  assert episodes.trace["thumb0"].shape[:2] == (3, 4) and episodes.trace["thumb0"].shape[-1] == 3


def test_report_counts_outcomes_checks_the_claim_and_draws_a_strip():
  from experiments.policy import report

  per_seed = [{"success_rate": 40.0, "outcomes": {"success": 2, "slip": 3}, "train_seconds": 1, "rollout_seconds": 2},
              {"success_rate": 60.0, "outcomes": {"success": 3, "crush": 1, "slip": 1}, "train_seconds": 1,
               "rollout_seconds": 2}]
  s = report.summarize(per_seed)
  assert s["success_rate"]["mean"] == 50.0 and s["success_rate"]["std"] == 10.0
  assert s["outcomes"] == {"success": 5, "slip": 4, "crush": 1} and list(s["outcomes"]) == ["success", "slip", "crush"]
  rate = lambda m, sd: {"summary": {"success_rate": {"mean": m, "std": sd}}}
  c = report.claim({"results": {"qpos": rate(5, 2), "wrench": rate(30, 5), "htt": rate(60, 10), "random": rate(20, 5)}})
  assert c["holds"] and all(o["robust"] for o in c["comparisons"]) and c["control"]["holds"]
  c = report.claim({"results": {"qpos": rate(5, 2), "wrench": rate(30, 5), "htt": rate(28, 10)}})
  assert c["ran"] and not c["holds"] and "does not hold" in report.claim_text(c)
  assert not report.claim({"results": {"qpos": rate(5, 2)}})["ran"]
  meta = {"policy": {"chunk": 10}, "ensemble_m": 0.01, "demos": {"used": 50}, "seeds": [0, 1], "rollouts": 50,
          "fingertips": ["gsmini", "xela"], "embedding": "spatial", "backbone": "bb"}
  outcome = lambda m, sd, **o: {"summary": {"success_rate": {"mean": m, "std": sd}, "outcomes": o}}
  q4 = report.q4_markdown({
      "lift": {**meta, "conditions": ["qpos", "htt"],
               "results": {"qpos": outcome(5, 2, success=5, crush=95), "htt": outcome(60, 10, success=60)}},
      "align": {**meta, "conditions": ["qpos"], "results": {"qpos": outcome(10, 0, success=10, jam=90)}}})
  assert "| observations | lift | align |" in q4
  assert "| qpos | 5.0 ± 2.0 (crush 95) | 10.0 ± 0.0 (jam 90) |" in q4 and "| qpos + HTT | 60.0 ± 10.0 | - |" in q4

  env = ScriptedEnv(3)
  episodes = run_episodes(env, [1, 2, 3], lambda f: np.zeros((3, 2, 2), np.float32), lambda obs: obs, ensemble_m=0.01,
                          chunk=2, record=True)
  picks = report.pick_episodes(episodes.outcome)
  assert picks == {"success": 0, "failure": 1}
  png = report.strip_png(episodes, picks, ("gsmini", "xela"), "test", qpos_names=("a", "b", "c"))
  assert png[:8] == b"\x89PNG\r\n\x1a\n"
  assert report.strip_png(episodes, {"success": 0, "failure": None}, ("gsmini", "xela"), "test")[:4] == b"\x89PNG"


# --- behaviour cloning -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def htt_demo_set(backbone_dir):
  embedder = policy_data.make_embedder("htt", backbone_dir, ("gsmini", "xela"))
  return policy_data.demo_set(synthetic_demos(), "htt", SMALL.chunk, embedder)


@pytest.fixture(scope="module")
def trained(htt_demo_set):
  return train_policy(htt_demo_set, A, SMALL, FAST, seed=0)


@pytest.mark.slow  # ~30 s from a cold compile cache (the train step's XLA compile), ~7 s warm
def test_overfit_on_a_few_demonstrations(htt_demo_set, trained):
  data = htt_demo_set
  first, last = trained.losses[0][1], trained.losses[-1][1]
  assert last < first / 8, trained.losses
  predict = predictor(A, SMALL, FAST, trained.params)
  pred = predict(data.features)
  err = np.abs(pred - data.targets_NxKxA)[data.mask_NxK]
  assert err.mean() < 0.05, err.mean()  # the demonstrated actions (|a| up to 0.8) are reproduced
  # The trained policy reads both its inputs: qpos and each fingertip's tactile tokens.
  for key in ("qpos", "tactile"):
    poked = dict(data.features)
    poked[key] = tuple(t + 1.0 for t in poked[key]) if key == "tactile" else poked[key] + 1.0
    assert np.abs(predict(poked) - pred).mean() > 1e-3, key


@pytest.mark.slow  # shares the overfit's compiled step; alone it pays the compile
def test_training_is_deterministic_for_a_seed(htt_demo_set, trained):
  again = train_policy(htt_demo_set, A, SMALL, FAST, seed=0)
  other = train_policy(htt_demo_set, A, SMALL, FAST, seed=1)
  jax.tree.map(np.testing.assert_array_equal, trained.params, again.params)
  assert trained.losses == again.losses
  assert any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(trained.params), jax.tree.leaves(other.params)))


# --- bad inputs ---------------------------------------------------------------------------------

def test_a_backbone_without_the_fingertip_encoder_is_refused_naming_both(tmp_path):
  path = tiny_backbone(tmp_path / "xela_only", sensors=("xela",))
  for condition in ("htt", "random"):
    with pytest.raises(PolicyError, match=r"no encoder for the fingertip sensor 'gsmini'") as e:
      policy_data.make_embedder(condition, str(path), ("gsmini", "xela"))
    assert str(path) in str(e.value)


def test_an_unseen_sensor_needs_encoder_for_and_then_reuses_an_optical_encoder(backbone_dir):
  with pytest.raises(PolicyError, match=r"'gelsight'.*--encoder_for gelsight=gsmini") as e:
    policy_data.make_embedder("htt", backbone_dir, ("gelsight", "xela"))
  assert str(backbone_dir) in str(e.value)
  zs = policy_data.make_embedder("htt", backbone_dir, ("gelsight", "xela"), encoder_for={"gelsight": "gsmini"})
  gs = policy_data.make_embedder("htt", backbone_dir, ("gsmini", "xela"))
  demo = policy_data.demo_observations(synthetic_demos(num=1))
  np.testing.assert_array_equal(zs.embed(demo["tactile"], demo["reference"])[0],
                                gs.embed(demo["tactile"], demo["reference"])[0])
  with pytest.raises(PolicyError, match="'tac02'"):
    policy_data.make_embedder("htt", backbone_dir, ("gelsight", "xela"), encoder_for={"gelsight": "tac02"})


def test_bad_conditions_and_flags_are_refused():
  with pytest.raises(PolicyError, match="'touch'"):
    policy_data.parse_conditions("qpos,touch")
  assert policy_data.parse_conditions("qpos, htt") == ("qpos", "htt")
  with pytest.raises(PolicyError, match="SENSOR=ENCODER"):
    policy_data.parse_encoder_for(["gelsight"])
  with pytest.raises(PolicyError, match="--backbone"):
    policy_data.make_embedder("htt", None, ("gsmini", "xela"))


# --- in the environments ------------------------------------------------------------------------

class Capped:
  """An environment with fewer control steps per episode (short tests)."""

  def __init__(self, env, max_steps):
    self.env, self.spec = env, dataclasses.replace(env.spec, max_steps=max_steps)

  def reset(self, seeds):
    return self.env.reset(seeds)

  def step(self, actions):
    return self.env.step(actions)


@pytest.mark.slow  # ~35 s alone, ~20 s of it Taxim's start-up (shared with the envs' tests in one session)
def test_closed_loop_rollouts_are_the_same_for_the_same_seeds(htt_demo_set, trained, backbone_dir):
  from data_pipelines import envs
  from experiments.policy.run import featurizer

  embedder = policy_data.make_embedder("htt", backbone_dir, ("gsmini", "xela"))
  featurize = featurizer("htt", htt_demo_set.normalizer, embedder)
  runs = []
  for _ in range(2):
    env = Capped(envs.make("lift", STEPS, fingertips=("gsmini", "xela")), max_steps=6)
    runs.append(run_episodes(env, 5000 + np.arange(STEPS), predictor(A, SMALL, FAST, trained.params), featurize,
                             ensemble_m=0.01, chunk=SMALL.chunk, record=True))
  a, b = runs
  np.testing.assert_array_equal(a.outcome, b.outcome)
  np.testing.assert_array_equal(a.length, b.length)
  for key in a.trace:
    np.testing.assert_array_equal(a.trace[key], b.trace[key], err_msg=key)
  assert np.abs(np.diff(a.trace["action"], axis=1)).max() > 0  # the policy did act on what it saw


def test_an_unknown_task_or_sensor_is_refused_naming_it(tmp_path):
  from experiments.policy.run import RunConfig, run_policy

  with pytest.raises(PolicyError, match=r"unknown task 'screw'.*'lift'"):
    run_policy(RunConfig(task="screw", conditions=("qpos",)), tmp_path / "a", log=None)
  with pytest.raises(PolicyError, match=r"'nosuch'"):
    run_policy(RunConfig(task="lift", conditions=("qpos",), fingertips=("nosuch", "xela")), tmp_path / "b",
               log=None)
  assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.slow
def test_the_table_end_to_end_resumes_and_the_cli_errors_in_one_line(tmp_path, backbone_dir):
  """Two expert demonstrations, two conditions x two seeds x two rollouts: every file, counts that
  add up, a rerun that keeps every finished piece, and the command line's one-line error."""
  import json
  import subprocess
  import sys

  from experiments.policy.run import RunConfig, run_policy
  from tests.conftest import REPO

  cfg = RunConfig(task="lift", conditions=("qpos", "htt"), backbone=str(backbone_dir), demos=2, seeds=2,
                  rollouts=2, policy=SMALL, train=dataclasses.replace(FAST, steps=30))
  out = tmp_path / "table"
  lines = []
  result = run_policy(cfg, out, log=lines.append)
  saved = json.loads((out / "result.json").read_text())
  assert saved["conditions"] == ["qpos", "htt"] and saved["demos"]["used"] == 2
  assert saved["rollout_seeds"][0] >= 1_000_000 and saved["demos"]["seed"] == 0
  for c in cfg.conditions:
    r = saved["results"][c]
    assert [p["seed"] for p in r["per_seed"]] == [0, 1]
    for p in r["per_seed"]:
      assert sum(p["outcomes"].values()) == 2
      assert p["success_rate"] == 50.0 * p["outcomes"].get("success", 0)
    assert (out / r["strip"]).stat().st_size > 0 and (out / "runs" / c / "seed1.json").exists()
  assert "qpos + HTT" in (out / "result.md").read_text() and not saved["claim"]["ran"]
  assert list((out / "demos").glob("lift-2demos-seed0-gsmini-xela.npz"))

  lines.clear()
  again = run_policy(cfg, out, log=lines.append)
  assert sum("kept from" in line for line in lines) == 4 and "loaded 2 demonstrations" in lines[0]
  assert again["results"]["htt"]["summary"] == result["results"]["htt"]["summary"]

  env = dict(__import__("os").environ, JAX_PLATFORMS="cpu", HTT_ALLOCATOR="system")
  proc = subprocess.run([sys.executable, "-m", "experiments.policy", "--task", "screw", "--obs", "qpos",
                         "--out", str(tmp_path / "cli")], cwd=REPO, env=env, capture_output=True, text=True,
                        timeout=300)
  assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
  assert proc.stderr.strip().splitlines()[-1].startswith("policy: error: unknown task 'screw'")
  assert not (tmp_path / "cli").exists()  # a rejected command leaves nothing behind
