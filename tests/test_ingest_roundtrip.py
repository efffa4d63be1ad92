"""Simulator -> raw recordings -> ingest gives the simulator's own store back (issue 9, acceptance 1).

The simulator builds a few episodes (no store needed: `simulator.build_episode`); they are written
once straight into a store (what `simulator.generate` does) and once as raw files a real rig
would leave (`ingest_export`: MP4 through OpenCV, CSV logs with timestamps jittered by up to 20 %
of a period at the sensors' real rates, every source on its own clock). Ingesting the raw files
must give the same windows: taxel frames bit for bit (nearest-sample selection, no
interpolation), optical frames within MPEG-4 error, the same references, wrenches and slip labels.
"""

import numpy as np
import pytest

from data_pipelines.ingest import export as ingest_export
from data_pipelines.ingest import recording as ingest
from data_pipelines.ingest import spec as recording_spec
from data_pipelines.sim import simulator
from data_pipelines.store import hpt_store
from htt_jax import sensors

PRESET = "tiny"


@pytest.fixture(scope="module")
def sim_episodes():
  preset = simulator.PRESETS[PRESET]
  plan = simulator.plan(preset, seed=0)
  wanted = [("pretrain", ("xela", "dtact9")), ("classification", ("xela", "dtact9")),
            ("slip", ("tac02",)), ("slip", ("dtact9",))]
  specs = [next(s for s in plan if (s.split, s.sensors) == w) for w in wanted]
  return [simulator.build_episode(s, preset, 0) for s in specs]


@pytest.fixture(scope="module")
def stores(sim_episodes, tmp_path_factory):
  root = tmp_path_factory.mktemp("roundtrip")
  hpt_store.write_shard(root / "sim", "sim", sim_episodes)
  hpt_store.finalize_dataset(root / "sim", pairs=[("xela", "dtact9")], provenance={"source": "simulator"})
  spec = ingest_export.export_recording(sim_episodes, root / "raw", optical="video", taxel="csv", seed=3)
  summary = ingest.ingest(spec, root / "ingested", progress=False)
  return hpt_store.open_dataset(root / "sim"), hpt_store.open_dataset(root / "ingested"), summary, spec


def _index(ds):
  return {(ds.episode_ids[ds._w_episode[w]], round(float(ds._w_start_time[w]), 6)): w
          for w in range(ds.num_windows)}


def test_every_window_comes_back(stores, sim_episodes):
  sim, got, summary, _ = stores
  assert summary["windows_dropped"] == 0 and summary["episodes"] == len(sim_episodes)
  assert set(_index(got)) == set(_index(sim))
  assert got.num_windows == sim.num_windows == sum(len(e.window_starts) for e in sim_episodes)
  assert got.manifest["splits"].keys() == sim.manifest["splits"].keys()


def test_taxel_windows_are_bit_exact_and_optical_within_video_error(stores):
  sim, got, _, _ = stores
  sim_index, got_index = _index(sim), _index(got)
  errors = []
  for key, w_sim in sim_index.items():
    a, b = sim.read_window(w_sim), got.read_window(got_index[key])
    assert a.frames.keys() == b.frames.keys()
    for s in a.frames:
      assert a.frames[s].shape == b.frames[s].shape and a.frames[s].dtype == b.frames[s].dtype
      np.testing.assert_array_equal(a.reference[s], b.reference[s])
      if sensors.get(s).is_optical:
        diff = np.abs(a.frames[s].astype(float) - b.frames[s].astype(float)).mean()
        errors.append(diff)
        assert diff < 5.0, (key, s, diff)
      else:
        np.testing.assert_array_equal(a.frames[s], b.frames[s])
  assert 0 < np.mean(errors) < 4.0  # MPEG-4 on 24x32 frames: ~3 grey levels (its own error)


def test_each_nominal_frame_is_its_own_recorded_sample(stores, sim_episodes):
  """Selection, not just closeness: every stored tick holds the sample recorded for it."""
  _, _, _, spec_path = stores
  spec = recording_spec.load(spec_path)
  for ep_spec, ep in zip(spec.episodes, sim_episodes):
    ingested, report = ingest.load_episode(ep_spec, spec.slip_params)
    for s in ep.sensors:
      period = 1.0 / sensors.get(s).rate_hz
      assert len(ingested.timestamps[s]) == len(ep.timestamps[s]) and report.gaps[s] == 0
      # De-jittered ticks sit on the simulator's stamps, far closer than the 20 % jitter.
      np.testing.assert_allclose(ingested.timestamps[s], ep.timestamps[s], atol=0.05 * period)
      if sensors.get(s).is_optical:
        own = np.abs(ingested.frames[s].astype(float) - ep.frames[s]).mean(axis=(1, 2, 3))
        assert own.max() < 5.0
      else:
        np.testing.assert_array_equal(ingested.frames[s], ep.frames[s])


def _tied_samples(ep, sensor, start):
  """Wrench rows nearest the window's last frame in the simulator's episode (ties included)."""
  i = int(np.flatnonzero(ep.timestamps[sensor] >= start - 1e-6)[0]) + sensors.get(sensor).frames_per_window - 1
  d = np.abs(ep.wrench_timestamps - ep.timestamps[sensor][i])
  return np.flatnonzero(d <= d.min() + 1e-9)


def test_slip_labels_and_wrench_are_the_simulators(stores, sim_episodes):
  sim, got, _, spec_path = stores
  by_id = {e.episode_id: e for e in sim_episodes}
  sim_index, got_index = _index(sim), _index(got)
  exact = tied = 0
  for key, w_sim in sim_index.items():
    sensor = sim.window_sensors(w_sim)[0]
    a, b = sim.labels([w_sim], sensor), got.labels([got_index[key]], sensor)
    np.testing.assert_array_equal(a["object_id"], b["object_id"])
    ep = by_id[key[0]]
    if ep.wrench is None:
      assert np.isnan(b["wrench"]).all() and b["slip"][0] == a["slip"][0] == -1
      continue
    rows = _tied_samples(ep, sensor, key[1])
    # The simulator stamps optical frames exactly between two F/T samples; on a real clock the
    # tie is broken by the estimated grids, so either neighbour is the right label.
    match = [r for r in rows if np.array_equal(ep.wrench[r], b["wrench"][0])]
    assert match and b["slip"][0] == ep.slip[match[0]], (key, rows)
    exact += len(rows) == 1
    tied += len(rows) > 1
    if len(rows) == 1:
      np.testing.assert_array_equal(a["wrench"], b["wrench"])
      np.testing.assert_array_equal(a["slip"], b["slip"])
  assert exact > 0 and tied > 0
  # Per F/T sample: the shared labeller on the logged wrench gives the simulator's labels.
  spec = recording_spec.load(spec_path)
  for ep_spec, ep in zip(spec.episodes, sim_episodes):
    if ep.slip is None:
      continue
    ingested, _ = ingest.load_episode(ep_spec, spec.slip_params)
    np.testing.assert_array_equal(ingested.wrench, ep.wrench)
    np.testing.assert_array_equal(ingested.slip, ep.slip)
    np.testing.assert_allclose(ingested.wrench_timestamps, ep.wrench_timestamps, atol=2e-4)
    assert set(np.unique(ep.slip)) == {0, 1, 2}


def test_taxel_normalisation_statistics_match(stores):
  sim, got, _, _ = stores
  for s in ("xela", "tac02"):
    np.testing.assert_allclose(got.norm_stats[s][0], sim.norm_stats[s][0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.norm_stats[s][1], sim.norm_stats[s][1], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(got.norm_stats["dtact9"][1], sim.norm_stats["dtact9"][1], rtol=0.15)
