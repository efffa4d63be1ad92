"""HPT-sim end to end: the tiny preset through the store (2 spawn workers), validated and complete."""

import json

import numpy as np
import pytest

from data_pipelines.sim import preview, simulator
from data_pipelines.sim.objects import CLASS_NAMES, PROBE_NAMES
from data_pipelines.store import hpt_store, validate
from htt_jax import sensors


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  return simulator.generate(tmp_path_factory.mktemp("sim") / "tiny", preset="tiny", seed=3, workers=2,
                            progress=False)


def test_tiny_passes_the_validator_and_holds_every_split_sensor_and_class(tiny):
  assert [p for p in validate.validate(tiny) if p.error] == []
  ds = hpt_store.open_dataset(tiny)
  m = ds.manifest
  assert set(m["splits"]) == {"pretrain", "classification", "force", "slip"}
  assert set(m["sensors"]) == {"xela", "tac02", "dtact9", "gsmini", "gelsight"}
  for s, entry in m["sensors"].items():
    spec = sensors.get(s)
    want = (24, 32, 3) if spec.is_optical else spec.frame_shape
    assert tuple(entry["frame_shape"]) == want and entry["frames_per_window"] == spec.frames_per_window
  for pair in sensors.PAIRS:  # pretraining sees both pairs; gelsight is never paired
    assert ds.windows("pretrain", sensors=pair).size > 0
  assert ds.windows("pretrain", sensors=("gelsight", "gsmini")).size == 0
  for split in ("force", "slip"):
    assert set(m["splits"][split]["sensors"]) == {"xela", "tac02", "dtact9", "gsmini", "gelsight"}
  for fold in ("train", "test"):
    w = ds.windows("classification", fold)
    assert set(ds.labels(w, "xela")["object_id"]) == set(range(20))  # object_id: any sensor
  assert m["provenance"]["classification_objects"] == list(CLASS_NAMES)


def test_folds_split_by_episode_and_pretraining_never_touches_evaluation_objects(tiny):
  root = tiny
  by_episode = {}
  for shard in hpt_store.read_manifest(root)["shards"]:
    table = json.loads((root / "shards" / shard["name"] / "shard.json").read_text())["episodes"]
    for eid, obj in zip(table["episode_id"], table["object_name"]):
      by_episode[eid] = obj
  pre = {o for e, o in by_episode.items() if e.startswith("pretrain/")}
  evaluation = {o for e, o in by_episode.items() if not e.startswith("pretrain/")}
  assert pre and not pre & evaluation
  assert pre.isdisjoint(CLASS_NAMES) and pre.isdisjoint(PROBE_NAMES)
  ds = hpt_store.open_dataset(root)
  folds = {}
  for w in range(ds.num_windows):  # every window of an episode carries the episode's fold
    folds.setdefault(int(ds._w_episode[w]), set()).add(int(ds._w_fold[w]))
  assert all(len(f) == 1 for f in folds.values())


def test_stored_episodes_are_the_seeds_episodes(tiny):
  """Same seed, same arrays: re-simulating planned episodes here reproduces the workers' output."""
  specs = simulator.plan(simulator.PRESETS["tiny"], seed=3)
  picks = [next(s for s in specs if s.split == split) for split in ("pretrain", "classification", "slip")]
  for spec in picks:
    ep = simulator.build_episode(spec, simulator.PRESETS["tiny"], 3)
    stored = preview.read_episode(tiny, spec.episode_id)
    for s in spec.sensors:
      assert np.array_equal(stored["frames"][s], ep.frames[s]), (spec.episode_id, s)
      assert np.array_equal(stored["timestamps"][s], ep.timestamps[s])
    if ep.slip is not None:
      assert np.array_equal(stored["slip"], ep.slip)
      assert np.array_equal(stored["wrench"], ep.wrench)


def test_slip_split_is_mostly_slide_with_a_static_lead_in(tiny):
  balance = hpt_store.read_manifest(tiny)["provenance"]["slip_class_balance"]
  assert 0.05 < balance["static"] < 0.3 and balance["slide"] > 0.65 and balance["incipient"] > 0


def test_preview_sheet_is_written(tiny, tmp_path):
  out = preview.make_sheet(tiny, tmp_path / "sheet.png")
  assert out.stat().st_size > 50_000


def test_generate_refuses_to_overwrite(tiny):
  with pytest.raises(FileExistsError, match="already exists"):
    simulator.generate(tiny, preset="tiny")
  with pytest.raises(KeyError, match="unknown preset"):
    simulator.generate(tiny.parent / "other", preset="huge")
