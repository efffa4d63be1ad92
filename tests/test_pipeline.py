"""Grain pipeline: content, pairing, epochs, determinism, exact resume, process sharding, probes."""

import dataclasses
import itertools
import json

import cv2
import numpy as np
import pytest

from data_pipelines import pipeline
from data_pipelines.store import hpt_store
from htt_jax import sensors
from htt_jax.preprocess import preprocess_window
from tests import store_fixtures as F

IMAGE = 16
PAIR_NAMES = [sensors.pair_name(p) for p in F.PAIRS]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  root = tmp_path_factory.mktemp("pipe") / "ds"
  F.build_dataset(root)
  return root


@pytest.fixture(scope="module")
def expected(root):
  """Every pretraining window of every sensor, preprocessed independently of the pipeline."""
  ds = hpt_store.open_dataset(root)
  out = {}
  for pair in F.PAIRS:
    for w in ds.windows("pretrain", sensors=pair):
      win = ds.read_window(w)
      out[int(w)] = {s: preprocess_window(ds.sensor_specs[s], win.frames[s], win.reference[s],
                                          *ds.norm_stats[s], IMAGE) for s in pair}
  return out


def _pretrain(root, seed=0, batch_size=8, **kw):
  return pipeline.pretrain_dataset(root, pairs=F.PAIRS, batch_size=batch_size, image_size=IMAGE,
                                   seed=seed, **kw)


def _identify(batch, expected):
  """Window id of every sample, per pair, by matching the taxel window, then checks the paired
  optical window is the same window's."""
  ids = {}
  for pair, name in zip(F.PAIRS, PAIR_NAMES):
    taxel, optical = pair
    got = []
    for i in range(len(batch[name][taxel])):
      sample = batch[name][taxel][i]
      match = [w for w, e in expected.items() if taxel in e and np.array_equal(e[taxel], sample)]
      assert len(match) == 1
      np.testing.assert_array_equal(batch[name][optical][i], expected[match[0]][optical])
      got.append(match[0])
    ids[name] = got
  return ids


def _take(it, n):
  return list(itertools.islice(it, n))


def _equal(a, b):
  return all(np.array_equal(a[p][s], b[p][s]) for p in a for s in a[p]) and a.keys() == b.keys()


def test_batches_hold_each_pair_preprocessed_and_paired(root, expected):
  batch = next(iter(_pretrain(root, batch_size=8)))
  assert list(batch) == PAIR_NAMES
  assert batch["xela+dtact9"]["xela"].shape == (4, 20, 48)
  assert batch["xela+dtact9"]["dtact9"].shape == (4, 4, IMAGE, IMAGE, 3)
  assert batch["tac02+gsmini"]["tac02"].shape == (4, 40, 75)
  assert batch["tac02+gsmini"]["gsmini"].shape == (4, 4, IMAGE, IMAGE, 3)
  assert all(v.dtype == np.float32 for g in batch.values() for v in g.values())
  _identify(batch, expected)  # every sample is a real window, both sensors from the same one


def test_each_epoch_of_a_pair_is_a_permutation_of_its_windows(root, expected):
  ds = hpt_store.open_dataset(root)
  n_a = len(ds.windows("pretrain", sensors=F.PAIRS[0]))
  per_pair = 3  # n_a = 18 windows: 6 batches per epoch
  batches = _take(iter(_pretrain(root, batch_size=2 * per_pair)), 2 * n_a // per_pair)
  order = sum((_identify(b, expected)["xela+dtact9"] for b in batches), [])
  epoch0, epoch1 = order[:n_a], order[n_a:]
  assert sorted(epoch0) == sorted(epoch1) == sorted(ds.windows("pretrain", sensors=F.PAIRS[0]).tolist())
  assert epoch0 != epoch1  # reshuffled each epoch


def test_same_seed_same_batches_other_seed_other_order(root, expected):
  a = _take(iter(_pretrain(root, seed=3)), 4)
  b = _take(iter(_pretrain(root, seed=3)), 4)
  c = _take(iter(_pretrain(root, seed=4)), 4)
  assert all(_equal(x, y) for x, y in zip(a, b))
  order = lambda bs: [_identify(x, expected) for x in bs]
  assert order(a) != order(c)


def test_restored_iterator_continues_exactly(root):
  it = iter(_pretrain(root, seed=1))
  reference = _take(it, 7)
  it = iter(_pretrain(root, seed=1))
  _take(it, 3)
  state = json.loads(json.dumps(it.get_state()))  # must survive a JSON checkpoint
  resumed = iter(_pretrain(root, seed=1))
  resumed.set_state(state)
  assert all(_equal(x, y) for x, y in zip(_take(resumed, 4), reference[3:]))


def test_process_shards_are_disjoint_and_cover_the_epoch(root, expected):
  ds = hpt_store.open_dataset(root)
  n = {name: len(ds.windows("pretrain", sensors=p)) for p, name in zip(F.PAIRS, PAIR_NAMES)}
  assert n["xela+dtact9"] == 18
  seen = {}
  for proc in range(2):
    # Global batch 12 over 2 processes: 6 per process, 3 per pair; 3 batches = 9 = half an epoch.
    batches = _take(iter(_pretrain(root, batch_size=12, process_index=proc, process_count=2)), 3)
    seen[proc] = {name: sum((_identify(b, expected)[name] for b in batches), []) for name in PAIR_NAMES}
  for name in PAIR_NAMES:
    a, b = set(seen[0][name]), set(seen[1][name])
    assert len(seen[0][name]) == len(a) == n[name] // 2
    assert not a & b
    assert a | b == set(ds.windows("pretrain", sensors=F.PAIRS[PAIR_NAMES.index(name)]).tolist())


def test_worker_processes_give_the_same_batches_and_resume(root):
  direct = _take(iter(_pretrain(root, seed=5)), 6)
  it = iter(_pretrain(root, seed=5, worker_count=2))
  try:
    first = _take(it, 4)
    state = json.loads(json.dumps(it.get_state()))
  finally:
    it.close()
  assert all(_equal(x, y) for x, y in zip(first, direct))
  it = iter(_pretrain(root, seed=5, worker_count=2))
  try:
    it.set_state(state)
    rest = _take(it, 2)
  finally:
    it.close()
  assert all(_equal(x, y) for x, y in zip(rest, direct[4:]))


def test_augment_hook_is_applied_per_sample_and_reproducible(root):
  def jitter(sample, rng):
    return {s: v + rng.normal(size=v.shape).astype(np.float32) for s, v in sample.items()}
  plain = next(iter(_pretrain(root, seed=2)))
  a = _take(iter(_pretrain(root, seed=2, augment=jitter)), 2)
  b = _take(iter(_pretrain(root, seed=2, augment=jitter)), 2)
  assert all(_equal(x, y) for x, y in zip(a, b))
  delta = a[0]["xela+dtact9"]["xela"] - plain["xela+dtact9"]["xela"]
  assert 0.8 < delta.std() < 1.2
  assert not np.allclose(delta[0], delta[1])  # each sample draws its own noise


def test_paired_dihedral_turns_both_sensors_of_a_sample_by_the_same_symmetry(root):
  from data_pipelines import augment
  from experiments.configs import htt_tiny
  from experiments.training import trainer
  ds = hpt_store.open_dataset(root)
  used = [s for pair in F.PAIRS for s in pair]
  aug = augment.PairedDihedral({s: ds.sensor_specs[s] for s in used}, {s: ds.norm_stats[s] for s in used})
  plain = next(iter(_pretrain(root, seed=3)))
  turned = next(iter(_pretrain(root, seed=3, augment=aug)))
  cfg = htt_tiny.get_config()
  cfg.pairs = [list(p) for p in F.PAIRS]
  assert trainer.pretrain_augment(cfg, ds) is None  # the paper's "none"
  cfg.data.augment = "dihedral"
  assert _equal(next(iter(_pretrain(root, seed=3, augment=trainer.pretrain_augment(cfg, ds)))), turned)
  seen = set()
  for (taxel, optical), name in zip(F.PAIRS, PAIR_NAMES):
    grid, stats = augment.TAXEL_GRIDS[taxel], ds.norm_stats[taxel]
    for i in range(len(plain[name][optical])):
      ks = [k for k in range(8) if np.array_equal(augment.turn(plain[name][optical][i], k), turned[name][optical][i])]
      kt = [k for k in range(8) if np.allclose(augment.turn_taxels(plain[name][taxel][i], k, grid, stats),
                                               turned[name][taxel][i], atol=1e-4)]
      assert len(ks) == 1 and ks == kt, (name, i, ks, kt)
      seen.add(ks[0])
  assert len(seen) > 1  # the symmetry is drawn per sample
  with pytest.raises(ValueError, match="square grid"):
    augment.PairedDihedral({"strip": dataclasses.replace(sensors.get("xela"), name="strip")},
                           {"strip": ds.norm_stats["xela"]})


def test_paired_dihedral_turns_only_the_sensors_it_is_given(root):
  from experiments.configs import htt_tiny
  from experiments.training import trainer
  ds = hpt_store.open_dataset(root)
  cfg = htt_tiny.get_config()
  cfg.pairs = [list(p) for p in F.PAIRS]
  cfg.data.augment = "dihedral"
  every = next(iter(_pretrain(root, seed=3, augment=trainer.pretrain_augment(cfg, ds))))
  cfg.data.augment_sensors = tuple(F.PAIRS[0])  # the first pair turns, the second stays as stored
  some = next(iter(_pretrain(root, seed=3, augment=trainer.pretrain_augment(cfg, ds))))
  plain = next(iter(_pretrain(root, seed=3)))
  first, second = PAIR_NAMES
  assert _equal({second: some[second]}, {second: plain[second]})
  assert _equal({first: some[first]}, {first: every[first]})  # the same draws as when all turn
  assert not _equal({first: some[first]}, {first: plain[first]})


def test_task_dataset_one_pass_covers_every_window_once_with_labels(root):
  ds = hpt_store.open_dataset(root)
  for split, fold, sensor in [("force", None, "gsmini"), ("classification", "test", "xela"),
                              ("classification", None, "dtact9")]:
    batches = list(pipeline.task_dataset(root, split=split, fold=fold, sensor=sensor, batch_size=4,
                                         image_size=IMAGE, seed=0, shuffle=False, repeat=False))
    ids = np.concatenate([b["window_id"] for b in batches])
    np.testing.assert_array_equal(np.sort(ids), ds.windows(split, fold, sensors=(sensor,)))
    for b in batches[:2]:
      for i, w in enumerate(b["window_id"]):
        win = ds.read_window(w, [sensor])
        np.testing.assert_array_equal(b["x"][i], preprocess_window(
            ds.sensor_specs[sensor], win.frames[sensor], win.reference[sensor],
            *ds.norm_stats[sensor], IMAGE))
        np.testing.assert_array_equal(b["wrench"][i], win.wrench)
        assert b["slip"][i] == win.slip and b["object_id"][i] == win.object_id
    if split == "force":
      assert np.isfinite(np.concatenate([b["wrench"] for b in batches])).all()
      assert set(np.concatenate([b["slip"] for b in batches])) <= {0, 1, 2}
    else:
      assert (np.concatenate([b["object_id"] for b in batches]) >= 0).all()


def test_task_dataset_shuffled_and_repeated_keeps_static_batches(root):
  it = iter(pipeline.task_dataset(root, split="force", fold="train", sensor="gsmini", batch_size=4,
                                  image_size=IMAGE, seed=0, shuffle=True, repeat=True))
  batches = _take(it, 6)  # more than one epoch (9 windows)
  assert all(b["x"].shape == (4, 4, IMAGE, IMAGE, 3) for b in batches)
  ids = np.concatenate([b["window_id"] for b in batches])
  assert list(ids[:4]) != sorted(ids[:4]) or list(ids[4:8]) != sorted(ids[4:8])


def test_reader_without_its_stream_cache_gives_the_same_batches(root, expected):
  """Scaled streams kept in memory (the default) and windows read from the store (cache_bytes=0)
  give the same arrays, bit for bit, for pretraining and task batches."""
  cached, read = (_take(iter(_pretrain(root, seed=4, cache_bytes=c)), 5) for c in (2**30, 0))
  assert all(_equal(x, y) for x, y in zip(cached, read))
  _identify(cached[0], expected)
  task = lambda c: list(pipeline.task_dataset(root, split="force", fold=None, sensor="gsmini",
                                              batch_size=4, image_size=IMAGE, seed=0, shuffle=True,
                                              repeat=False, cache_bytes=c))
  for x, y in zip(task(2**30), task(0), strict=True):
    np.testing.assert_array_equal(x["x"], y["x"])


def test_reader_keeps_the_smallest_streams_that_fit_its_budget(root):
  ds = hpt_store.open_dataset(root)
  windows = {s: ds.windows("pretrain", sensors=p) for p in F.PAIRS for s in p}

  def rows(s):  # distinct (shard, row) pairs the sensor's windows cover
    shard, first = ds.frame_rows(s, windows[s])
    covered = first[:, None] + np.arange(ds.sensor_specs[s].frames_per_window)
    return len({(k, r) for k, rs in zip(shard.tolist(), covered.tolist()) for r in rs})

  # Scaled bytes per sensor: rows used x float32 frame at the model's size.
  size = {s: rows(s) * 4 * (IMAGE * IMAGE * 3 if ds.sensor_specs[s].is_optical
                            else ds.frame_shapes[s][0]) for s in windows}
  order = sorted(windows, key=size.get)
  assert size[order[0]] < size[order[1]] < size[order[2]]
  budget = size[order[0]] + size[order[1]]
  assert sorted(pipeline._Reader(ds, IMAGE, windows, budget)._rows) == sorted(order[:2])
  assert list(pipeline._Reader(ds, IMAGE, windows, budget - 1)._rows) == order[:1]
  assert pipeline._Reader(ds, IMAGE, windows, 0)._rows == {}
  # A window of another split is refused by a reader whose cache holds only pretraining rows.
  reader = pipeline._Reader(ds, IMAGE, windows, sum(size.values()))
  other = ds.windows("classification", sensors=F.PAIRS[0])[:1]
  with pytest.raises(KeyError, match="not one of the windows this reader was built for"):
    reader.sensor_batch(F.PAIRS[0][1], other)


def test_batches_reach_the_cpu_device_without_a_copy(root):
  """Batch arrays start on a 64-byte boundary, so XLA's CPU client wraps them instead of copying
  (the trainer's device_put of each batch costs no memcpy)."""
  import jax

  from data_pipelines import host_memory
  pretrain = next(iter(_pretrain(root)))
  task = next(iter(pipeline.task_dataset(root, split="classification", fold="train", sensor="dtact9",
                                         batch_size=2, image_size=IMAGE, seed=0, shuffle=False,
                                         repeat=False)))
  arrays = [x for group in pretrain.values() for x in group.values()] + [task["x"]]
  for x in arrays:
    assert x.ctypes.data % host_memory.ALIGNMENT == 0
    assert jax.device_put(x).unsafe_buffer_pointer() == x.ctypes.data
  misaligned = host_memory.aligned_empty((4 * 1024 + 1,), np.uint8)[1:].view(np.float32)
  assert jax.device_put(misaligned).unsafe_buffer_pointer() != misaligned.ctypes.data  # a copy


def test_preprocess_window_formula():
  spec = sensors.get("dtact9")
  rng = np.random.default_rng(0)
  frames = rng.integers(0, 256, (4, 24, 32, 3), dtype=np.uint8)
  ref = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
  mean, std = np.array([1.0, -2.0, 3.0], np.float32), np.array([10.0, 20.0, 5.0], np.float32)
  same_size = preprocess_window(spec, frames, ref, mean, std, None)
  # frames / std - (ref + mean) / std in float32: a few ulps of 255 / std (= 51 here) at most.
  ulps = 4 * np.finfo(np.float32).eps * 255 / std.min()
  np.testing.assert_allclose(same_size, (frames.astype(np.float64) - ref - mean) / std, rtol=0, atol=ulps)
  small = preprocess_window(spec, frames, ref, mean, std, 8)
  assert small.shape == (4, 8, 8, 3) and small.dtype == np.float32
  area = cv2.resize(frames[2].astype(np.float32) - ref, (8, 8), interpolation=cv2.INTER_AREA)
  np.testing.assert_allclose(small[2], (area - mean) / std, rtol=1e-5, atol=1e-5)
  taxel = sensors.get("xela")
  x = rng.standard_normal((20, 48)).astype(np.float32)
  r = rng.standard_normal(48).astype(np.float32)
  np.testing.assert_allclose(preprocess_window(taxel, x, r, np.zeros(48), np.full(48, 2.0), 64),
                             (x - r) / 2, rtol=1e-6)
  with pytest.raises(ValueError, match="dtact9"):
    preprocess_window(spec, frames, ref[:10], mean, std, 8)


def test_normalised_pretraining_taxels_have_zero_mean_unit_std(root):
  batches = _take(iter(_pretrain(root, batch_size=36)), 2)  # 18 per pair = one full epoch of A
  x = batches[0]["xela+dtact9"]["xela"].reshape(-1, 48)
  # Stats come from all pretraining frames; windows overlap and skip a few tail frames, so
  # agreement is approximate.
  assert np.abs(x.mean(0)).max() < 0.25
  assert np.abs(x.std(0) - 1).max() < 0.25


def test_bad_selections_raise_naming_the_manifest(root):
  with pytest.raises(KeyError, match="manifest.json: unknown sensor 'foo'"):
    pipeline.pretrain_dataset(root, pairs=[("xela", "foo")], batch_size=2, image_size=IMAGE, seed=0)
  with pytest.raises(ValueError, match="manifest.json: split 'slip' fold None has no windows"):
    pipeline.task_dataset(root, split="slip", fold=None, sensor="gsmini", batch_size=2,
                          image_size=IMAGE, seed=0, shuffle=False, repeat=False)
  with pytest.raises(ValueError, match="not divisible by the 2 pairs"):
    _pretrain(root, batch_size=7)
  with pytest.raises(ValueError, match="process_count"):
    _pretrain(root, batch_size=8, process_count=3)


def test_iterator_state_round_trips_through_an_orbax_checkpoint(root, tmp_path):
  import grain
  import orbax.checkpoint as ocp
  it = iter(_pretrain(root, seed=7))
  _take(it, 2)
  with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
    mngr.save(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
    mngr.wait_until_finished()
  expect = _take(it, 2)
  resumed = iter(_pretrain(root, seed=7))
  with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
    mngr.restore(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(resumed)))
  assert all(_equal(x, y) for x, y in zip(_take(resumed, 2), expect))
