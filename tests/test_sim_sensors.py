"""HPT-sim sensor models: taxel readings track force, paired sensors agree, references are contact-free."""

import numpy as np
import pytest

from data_pipelines.sim import episodes as sim_episodes
from data_pipelines.sim import objects as sim_objects
from data_pipelines.sim import optical as sim_optical
from data_pipelines.sim import taxel as sim_taxel
from htt_jax import sensors

SHAPE = (24, 32)


def _ranks(x):
  r = np.empty(len(x))
  r[np.argsort(x, kind="stable")] = np.arange(len(x))
  return r


def _spearman(a, b):
  return float(np.corrcoef(_ranks(a), _ranks(b))[0, 1])


def _obj(name):
  return next(o for o in sim_objects.CLASSIFICATION_OBJECTS if o.name == name)


@pytest.mark.parametrize("probe", [0, 1, 3])
def test_xela_z_sum_tracks_normal_force_on_the_rig(probe):
  ep, res = sim_episodes.rig_episode("force/0", "force", "train", "xela", sim_objects.PROBES[probe],
                                     4.0, 0.1, SHAPE, (7, probe))
  z = sim_taxel.z_channels(sim_taxel.XELA, ep.frames["xela"]).sum(1)
  normal = np.interp(ep.timestamps["xela"], ep.wrench_timestamps, -ep.wrench[:, 2])
  assert normal.max() > 2.0
  assert np.corrcoef(z, normal)[0, 1] > 0.9


def test_tac02_reads_shear_in_the_direction_of_the_applied_shear():
  corr = []
  for seed in range(3):
    ep, _ = sim_episodes.rig_episode("force/0", "force", "train", "tac02", sim_objects.PROBES[1],
                                     4.0, 0.1, SHAPE, (3, seed))
    f = (ep.frames["tac02"] - ep.reference["tac02"]).reshape(len(ep.frames["tac02"]), -1, 3).sum(1)
    fx = np.interp(ep.timestamps["tac02"], ep.wrench_timestamps, ep.wrench[:, 0])
    corr.append(np.corrcoef(f[:, 0], fx)[0, 1])
  assert min(corr) > 0.8


@pytest.mark.parametrize("pair,name", [(("xela", "dtact9"), "orange"), (("tac02", "gsmini"), "baseball"),
                                       (("xela", "dtact9"), "Allen key"), (("tac02", "gsmini"), "pot mat")])
def test_paired_sensors_normal_proxies_rise_and_fall_together(pair, name):
  ep = sim_episodes.pair_episode("classification/0", "classification", "train", pair, _obj(name), "press",
                                 2.0, 0.1, SHAPE, (11, len(name)))
  taxel, optical = pair
  z = sim_taxel.z_channels(sim_taxel.MODELS[taxel], ep.frames[taxel] - ep.reference[taxel]).sum(1)
  z20 = np.interp(ep.timestamps[optical], ep.timestamps[taxel], z)
  diff = np.abs(ep.frames[optical].astype(np.float32) - ep.reference[optical].astype(np.float32))
  proxy = diff.mean(axis=(1, 2, 3))
  assert _spearman(z20, proxy) > 0.8
  # Both show the contact: the lead-in is quiet, the squeeze is not.
  lead = ep.timestamps[optical] < 0.14
  assert z20[~lead].max() > 10 * max(np.abs(z20[lead]).max(), 1e-3 * np.abs(z20).max())


@pytest.mark.parametrize("sensor", sorted(sim_optical.MODELS) + sorted(sim_taxel.MODELS))
def test_reference_frame_is_contact_free(sensor):
  ep, res = sim_episodes.rig_episode("slip/0", "slip", "train", sensor, sim_objects.PROBES[2], 4.0, 0.1,
                                     SHAPE, (5, 1))
  ts = ep.timestamps[sensor]
  spec = sensors.get(sensor)
  assert len(ts) == int(4.0 * spec.rate_hz)  # rate and duration as in the registry
  k_ref = int(np.argmin(np.abs(res.t - ts[0])))
  assert res.pressure[k_ref].max() == 0.0 and res.wrench[k_ref, 2] == 0.0
  assert np.array_equal(ep.reference[sensor], ep.frames[sensor][0])
  frames = ep.frames[sensor].astype(np.float32)
  change = np.percentile(np.abs(frames - frames[0]).reshape(len(frames), -1), 99.5, axis=1)
  # The second frame is also before contact: it differs from the reference by noise only,
  # far less than any frame in contact does.
  assert ts[1] < res.t[np.argmax(res.pressure.max(axis=1) > 0)]
  assert change[1] * 3 < change.max()


def test_same_seed_same_arrays_other_seed_other_arrays():
  def make(seed):
    return sim_episodes.pair_episode("pretrain/0", "pretrain", "train", ("tac02", "gsmini"),
                                     sim_objects.random_object(np.random.default_rng(1), 1), "slide",
                                     1.0, 0.1, SHAPE, seed)
  a, b, c = make((1, 2)), make((1, 2)), make((1, 3))
  for s in ("tac02", "gsmini"):
    assert np.array_equal(a.frames[s], b.frames[s])
    assert not np.array_equal(a.frames[s], c.frames[s])


def test_optical_models_look_different():
  refs = {}
  for name in sim_optical.MODELS:
    ep, _ = sim_episodes.rig_episode("force/0", "force", "train", name, sim_objects.PROBES[0], 4.0, 0.1,
                                     (48, 64), (2, 2))
    refs[name] = ep.reference[name].astype(np.float32)
  names = sorted(refs)
  for i, a in enumerate(names):
    for b in names[i + 1:]:
      assert np.abs(refs[a] - refs[b]).mean() > 10, (a, b)
  # 9DTact: grey-white translucent gel, bright; the GelSight Mini calibration: coloured, darker.
  d = refs["dtact9"]
  assert d.mean() > 140 and np.abs(d.mean(axis=(0, 1)) - d.mean()).max() < 15
  # Markers on the GelSight models: small dark blobs, absent on 9DTact.
  for name, markers in (("gsmini", True), ("gelsight", True), ("dtact9", False)):
    gray = refs[name].mean(-1)
    smooth = np.array(gray)
    for _ in range(3):
      smooth = 0.25 * (np.roll(smooth, 2, 0) + np.roll(smooth, -2, 0) + np.roll(smooth, 2, 1) + np.roll(smooth, -2, 1))
    dark = (smooth - gray)[4:-4, 4:-4]
    assert (dark.max() > 25) == markers, name
