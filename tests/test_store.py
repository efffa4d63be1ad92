"""HPT store: bit-exact round trip, labels, atomic shards, statistics, plain-tensorstore layout."""

import concurrent.futures
import dataclasses
import json
import multiprocessing
import os

import numpy as np
import pytest
import tensorstore as ts

from data_pipelines.store import hpt_store, zarr_arrays
from data_pipelines.store.channel_stats import ChannelStats
from data_pipelines.store.episode import SPLITS
from data_pipelines.store.zarr_arrays import StoreError
from htt_jax import sensors
from tests import store_fixtures as F


def _expected_first(ep, s, start):
  """Independent statement of the window rule: first timestamp >= start (1 us slack)."""
  return int(np.flatnonzero(ep.timestamps[s] >= start - 1e-6)[0])


@pytest.fixture
def dataset(tmp_path, monkeypatch):
  F.small_chunks(monkeypatch)
  episodes = F.build_dataset(tmp_path / "ds")
  return hpt_store.open_dataset(tmp_path / "ds"), {e.episode_id: e for e in episodes}


def test_round_trip_is_bit_exact_for_every_window_and_sensor(dataset):
  ds, episodes = dataset
  crossed = {s: 0 for s in ("gsmini", "dtact9", "xela", "tac02")}
  checked = 0
  for w in range(ds.num_windows):
    win = ds.read_window(w)
    ep = episodes[win.episode_id]
    assert set(win.frames) == set(ep.sensors)
    for s in ep.sensors:
      fpw = sensors.get(s).frames_per_window
      i = _expected_first(ep, s, win.start_time)
      assert win.frames[s].shape[0] == fpw == {"gsmini": 4, "dtact9": 4, "xela": 20, "tac02": 40}[s]
      assert win.frames[s].dtype == ep.frames[s].dtype
      np.testing.assert_array_equal(win.frames[s], ep.frames[s][i:i + fpw])
      np.testing.assert_array_equal(win.reference[s], ep.reference[s])
      checked += 1
      # Count windows whose rows span two shard files of the stored array.
      _, store = ds._array(int(ds._w_shard[w]), s, "frames")
      rows = store.chunk_layout.write_chunk.shape[0]
      first = int(ds._w_first_frame[w, ds.sensor_names.index(s)])
      crossed[s] += first // rows != (first + fpw - 1) // rows
  assert checked > 100
  assert all(n > 0 for n in crossed.values()), crossed


def test_window_labels_are_the_wrench_sample_nearest_the_last_frame(dataset):
  ds, episodes = dataset
  ids = ds.windows("force")
  assert len(ids) > 0
  for w in ids:
    win = ds.read_window(w)
    ep = episodes[win.episode_id]
    (s,) = ep.sensors
    last_t = ep.timestamps[s][_expected_first(ep, s, win.start_time) + sensors.get(s).frames_per_window - 1]
    k = int(np.argmin(np.abs(ep.wrench_timestamps - last_t)))
    np.testing.assert_array_equal(win.wrench, ep.wrench[k])
    assert win.slip == ep.slip[k]
    assert win.object_id == -1
  pre = ds.read_window(ds.windows("pretrain")[0])
  assert np.all(np.isnan(pre.wrench)) and pre.slip == -1
  cls = ds.windows("classification", "test", sensors=("xela",))
  assert {ds.read_window(w).object_id for w in cls} == {episodes[ds.read_window(w).episode_id].object_id
                                                         for w in cls}


def test_window_selection_by_split_fold_and_sensors(dataset):
  ds, episodes = dataset
  for split in SPLITS:
    for s in ds.sensor_names:
      ids = ds.windows(split, sensors=(s,))
      expect = sum(len(e.window_starts) for e in episodes.values() if e.split == split and s in e.sensors)
      assert len(ids) == expect
  pair_a = ds.windows("pretrain", sensors=("xela", "dtact9"))
  assert len(pair_a) == ds.manifest["pair_windows"]["xela+dtact9"]["pretrain"] > 0
  assert all(set(ds.window_sensors(w)) == {"xela", "dtact9"} for w in pair_a)
  test_ids = ds.windows("classification", "test")
  assert all(episodes[ds.read_window(w).episode_id].fold == "test" for w in test_ids)
  with pytest.raises(KeyError, match="manifest.json: unknown sensor 'nope'"):
    ds.windows("pretrain", sensors=("nope",))


def test_norm_stats_are_per_channel_stats_of_reference_subtracted_frames(dataset):
  ds, episodes = dataset
  for s in ds.sensor_names:
    pre = [e for e in episodes.values() if e.split == "pretrain" and s in e.sensors]
    assert pre, s
    c = ds.frame_shapes[s][-1]
    diff = np.concatenate([(e.frames[s].astype(np.float64) - e.reference[s]).reshape(-1, c) for e in pre])
    mean, std = ds.norm_stats[s]
    assert mean.dtype == std.dtype == np.float32
    np.testing.assert_allclose(mean, diff.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(std, np.where(diff.std(0) < 1e-6, 1.0, diff.std(0)), rtol=1e-5)
    assert ds.manifest["norm_stats"][s]["source"] == "pretrain"


def test_channel_stats_merge_equals_one_pass_and_constant_channels_get_unit_std():
  rng = np.random.default_rng(0)
  x = np.concatenate([rng.normal(1e4, 3.0, (5000, 2)), np.full((5000, 1), 7.0)], axis=1)
  acc = ChannelStats.empty(3)
  for part in np.array_split(x, 7):
    acc = acc.merge(ChannelStats.of(part))
  mean, std = acc.mean_std()
  np.testing.assert_allclose(mean, x.mean(0), rtol=1e-6)
  np.testing.assert_allclose(std[:2], x.std(0)[:2], rtol=1e-4)
  assert std[2] == 1.0


def test_norm_stats_fall_back_to_all_data_of_a_sensor_absent_from_pretraining(tmp_path):
  eps = [F.make_episode(0, ("gelsight",), split="classification", object_id=1),
         F.make_episode(1, ("gelsight",), split="force", with_wrench=True),
         F.make_episode(2, ("xela", "dtact9"))]
  hpt_store.write_shard(tmp_path, "a", eps)
  m = hpt_store.finalize_dataset(tmp_path, pairs=[("xela", "dtact9")], provenance={})
  diff = np.concatenate([(e.frames["gelsight"].astype(np.float64) - e.reference["gelsight"]).reshape(-1, 3)
                         for e in eps[:2]])
  assert m["norm_stats"]["gelsight"]["source"] == "all"
  np.testing.assert_allclose(m["norm_stats"]["gelsight"]["mean"], diff.mean(0), rtol=1e-5)
  np.testing.assert_allclose(m["norm_stats"]["gelsight"]["std"], diff.std(0), rtol=1e-5)


def test_manifest_carries_specs_so_unregistered_sensors_open(tmp_path):
  custom = sensors.SensorSpec(name="custom9", family="taxel", rate_hz=50.0, frame_shape=(9,),
                              patch_time=2)
  sensors.register(custom)
  try:
    hpt_store.write_shard(tmp_path, "a", [F.make_episode(0, ("custom9", "xela"))])
    hpt_store.finalize_dataset(tmp_path, pairs=[("custom9", "xela")], provenance={"who": "test"})
  finally:
    del sensors._REGISTRY["custom9"]
  ds = hpt_store.open_dataset(tmp_path)
  assert ds.sensor_specs["custom9"] == custom
  assert ds.manifest["sensors"]["custom9"]["spec"] == json.loads(json.dumps(dataclasses.asdict(custom)))
  assert ds.read_window(0, ["custom9"]).frames["custom9"].shape == (10, 9)
  assert ds.manifest["provenance"] == {"who": "test"}


def _failing(episodes, after):
  for i, e in enumerate(episodes):
    if i == after:
      raise RuntimeError("simulated crash")
    yield e


def test_a_crashed_write_leaves_no_shard_and_finalize_ignores_leftovers(tmp_path):
  eps = list(F.pretrain_episodes(0, 3))
  with pytest.raises(RuntimeError, match="simulated crash"):
    hpt_store.write_shard(tmp_path, "s0", _failing(eps, after=2))
  assert os.listdir(tmp_path / "shards") == []
  # A hard crash (no cleanup) leaves a temp folder; it must not count as a shard.
  (tmp_path / "shards" / ".tmp-s9-1-abc" / "streams").mkdir(parents=True)
  with pytest.raises(StoreError, match="no complete shards"):
    hpt_store.finalize_dataset(tmp_path, pairs=F.PAIRS, provenance={})
  assert not (tmp_path / "manifest.json").exists()
  hpt_store.write_shard(tmp_path, "s0", eps)
  with pytest.raises(FileExistsError, match="s0"):
    hpt_store.write_shard(tmp_path, "s0", eps)
  m = hpt_store.finalize_dataset(tmp_path, pairs=F.PAIRS, provenance={})
  assert [sh["name"] for sh in m["shards"]] == ["s0"]
  with pytest.raises(StoreError, match="missing manifest.json"):
    hpt_store.open_dataset(tmp_path / "shards")


def test_bad_episode_is_rejected_naming_it_and_nothing_is_left(tmp_path):
  ep = F.make_episode(0, ("xela", "dtact9"))
  ep.window_starts = np.array([0.0, 0.95])  # the second window runs off the end
  with pytest.raises(ValueError, match="episode 'pretrain/00000': window at 0.9500 s"):
    hpt_store.write_shard(tmp_path, "bad", [ep])
  ep = F.make_episode(1, ("xela",))
  ep.frames["xela"] = ep.frames["xela"][:, :40]
  with pytest.raises(ValueError, match="pretrain/00001.*xela.*48"):
    hpt_store.write_shard(tmp_path, "bad", [ep])
  assert os.listdir(tmp_path / "shards") == []


def _write_one(args):
  root, name, first = args
  return hpt_store.write_shard(root, name, F.pretrain_episodes(first, 2))["counts"]["episodes"]


def test_concurrent_writers_of_different_shards(tmp_path):
  ctx = multiprocessing.get_context("spawn")
  with concurrent.futures.ProcessPoolExecutor(2, mp_context=ctx) as pool:
    counts = list(pool.map(_write_one, [(str(tmp_path), "w0", 0), (str(tmp_path), "w1", 10)]))
  assert counts == [2, 2]
  m = hpt_store.finalize_dataset(tmp_path, pairs=F.PAIRS, provenance={})
  assert m["counts"]["episodes"] == 4 and len(m["shards"]) == 2
  assert len(hpt_store.open_dataset(tmp_path).episode_ids) == 4


def test_duplicate_episode_across_shards_is_refused(tmp_path):
  hpt_store.write_shard(tmp_path, "a", [F.make_episode(0)])
  hpt_store.write_shard(tmp_path, "b", [F.make_episode(0)])
  with pytest.raises(StoreError, match="episode 'pretrain/00000' is also in shard 'a'"):
    hpt_store.finalize_dataset(tmp_path, pairs=F.PAIRS[:1], provenance={})


def test_flipped_byte_is_detected_naming_array_and_chunk(dataset):
  ds, _ = dataset
  w = int(ds.windows("pretrain", sensors=("dtact9",))[0])
  path, store = ds._array(int(ds._w_shard[w]), "dtact9", "frames")
  first = int(ds._w_first_frame[w, ds.sensor_names.index("dtact9")])
  shard_file = zarr_arrays.chunk_file(path, store, first)
  data = bytearray(open(shard_file, "rb").read())
  data[len(data) // 3] ^= 0x10
  open(shard_file, "wb").write(bytes(data))
  fresh = hpt_store.open_dataset(ds.path)
  with pytest.raises(StoreError) as e:
    fresh.read_window(w)
  assert path in str(e.value) and shard_file in str(e.value) and "Digest mismatch" in str(e.value)


def test_plain_tensorstore_reads_the_documented_layout(dataset):
  """Someone with only tensorstore and the module docstring reads a window and its labels."""
  ds, episodes = dataset
  root = ds.path
  manifest = json.loads((root / "manifest.json").read_text())
  open_ = lambda p: ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": str(p)}}).result()
  shard_name = next(sh["name"] for sh in manifest["shards"] if sh["name"] == "force")
  sdir = root / "shards" / shard_name
  shard = json.loads((sdir / "shard.json").read_text())
  first = open_(sdir / "windows" / "first_frame").read().result()
  starts = open_(sdir / "windows" / "start_time").read().result()
  episode = open_(sdir / "windows" / "episode").read().result()
  wrench = open_(sdir / "windows" / "wrench").read().result()
  ref_rows = open_(sdir / "windows" / "reference").read().result()
  j = shard["sensors"].index("gsmini")
  w = int(np.flatnonzero(first[:, j] >= 0)[1])
  fpw = manifest["sensors"]["gsmini"]["frames_per_window"]
  frames = open_(sdir / "streams" / "gsmini" / "frames")[first[w, j]:first[w, j] + fpw].read().result()
  reference = open_(sdir / "streams" / "gsmini" / "reference")[ref_rows[w, j]].read().result()
  ep = episodes[shard["episodes"]["episode_id"][episode[w]]]
  i = _expected_first(ep, "gsmini", starts[w])
  np.testing.assert_array_equal(frames, ep.frames["gsmini"][i:i + fpw])
  np.testing.assert_array_equal(reference, ep.reference["gsmini"])
  k = int(np.argmin(np.abs(ep.wrench_timestamps - ep.timestamps["gsmini"][i + fpw - 1])))
  np.testing.assert_array_equal(wrench[w, j], ep.wrench[k])
  offsets = open_(sdir / "streams" / "gsmini" / "offsets").read().result()
  assert offsets[-1] == open_(sdir / "streams" / "gsmini" / "frames").shape[0]
  assert manifest["vocab"]["splits"][open_(sdir / "windows" / "split")[w].read().result()] == ep.split
