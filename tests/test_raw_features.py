"""experiments.evaluation.raw_features: the group map names every column of the raw statistics,
and benchmarks.sim_learnability --groups scores each group."""

import numpy as np

from experiments.evaluation import raw_features
from htt_jax import sensors


def test_feature_groups_partition_the_columns_in_order():
  rng = np.random.default_rng(0)
  for name in ("gsmini", "dtact9", "xela", "tac02"):
    spec = sensors.get(name)
    if spec.is_optical:
      feats = raw_features.optical_features(rng.normal(size=(2, 4, 24, 32, 3)).astype(np.float32))
    else:
      feats = raw_features.taxel_features(rng.normal(size=(2, 20) + spec.frame_shape).astype(np.float32))
    groups = raw_features.feature_groups(spec)
    cols = np.concatenate(list(groups.values()))
    np.testing.assert_array_equal(cols, np.arange(feats.shape[1]), err_msg=name)


def test_taxel_groups_point_at_their_statistics():
  spec = sensors.get("xela")
  d = np.random.default_rng(1).normal(size=(3, 20) + spec.frame_shape).astype(np.float32)
  feats, groups = raw_features.taxel_features(d), raw_features.feature_groups(spec)
  z = d.reshape(3, 20, -1, 3)[..., 2].mean(1)
  np.testing.assert_allclose(feats[:, groups["total"][0]], z.sum(1), rtol=1e-5)
  np.testing.assert_allclose(feats[:, groups["sorted_load"]], np.sort(z, 1), rtol=1e-5)


def test_sim_learnability_scores_each_group_alone_and_without_it(tiny_dataset):
  from benchmarks import sim_learnability
  from data_pipelines.store import hpt_store

  ds = hpt_store.open_dataset(tiny_dataset)
  res = sim_learnability.classification(ds, "xela", every=4, groups=True)
  assert set(res["groups"]) == set(raw_features.feature_groups(ds.sensor_specs["xela"]))
  for cell in res["groups"].values():
    assert 0.0 <= cell["alone"] <= 1.0 and 0.0 <= cell["all_but"] <= 1.0
  assert "groups" not in sim_learnability.classification(ds, "xela", every=4)
