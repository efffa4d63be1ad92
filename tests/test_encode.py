"""htt_jax.encode: equals the probes' embeddings, batched == unbatched, clear errors, light import."""


import jax
import numpy as np
import pytest

import htt_jax
from data_pipelines.store import hpt_store
from experiments.configs import htt_tiny
from experiments.evaluation.probe.data import read_fold
from experiments.evaluation.probe.train import pooled_features
from htt_jax.backbone import export_backbone, load_backbone
from htt_jax.model.htt import HTT, ModelConfig


def make_backbone(store_dir, out_dir, seed=0):
  """A freshly initialised htt_tiny backbone with the store's statistics (quality irrelevant)."""
  cfg = htt_tiny.get_config()
  model = HTT.create(ModelConfig.from_config(cfg.model), cfg.sensors, cfg.pairs)
  params = jax.jit(lambda k: model.init(k, with_heads=False))(jax.random.key(seed))
  store = hpt_store.open_dataset(store_dir)
  path = export_backbone(out_dir, model, params, {s: store.norm_stats[s] for s in cfg.sensors},
                         {"made_by": "tests"})
  return load_backbone(path)


@pytest.fixture(scope="module")
def backbone(tiny_dataset, tmp_path_factory):
  return make_backbone(tiny_dataset, tmp_path_factory.mktemp("encode") / "backbone")


@pytest.mark.parametrize("sensor", ["gsmini", "xela"])
def test_encode_equals_probe_embeddings_batched_and_unbatched(tiny_dataset, backbone, sensor):
  n = 4
  fold = read_fold(tiny_dataset, "classification", sensor, "test",
                   image_size=backbone.model.config.image_size,
                   norm_stats=backbone.norm_stats[sensor], max_windows=n)
  probe_z = pooled_features(backbone.model, backbone.params, sensor, fold.x, batch=64)
  store = hpt_store.open_dataset(tiny_dataset)
  windows = [store.read_window(int(w), [sensor]) for w in fold.window_ids]
  one = np.stack([htt_jax.encode(backbone, sensor, w) for w in windows])  # reference stored with it
  frames = np.stack([w.frames[sensor] for w in windows])
  refs = np.stack([w.reference[sensor] for w in windows])
  batched = htt_jax.encode(backbone, sensor, frames, reference=refs)
  assert batched.shape == (n, backbone.model.config.dim)
  np.testing.assert_allclose(batched, probe_z, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(one, batched, rtol=1e-5, atol=1e-5)
  # Extra leading axes are kept; a shared reference broadcasts over the batch.
  grid = htt_jax.encode(backbone, sensor, frames.reshape((2, 2) + frames.shape[1:]),
                        reference=refs.reshape((2, 2) + refs.shape[1:]))
  np.testing.assert_allclose(grid.reshape(n, -1), batched, rtol=1e-5, atol=1e-5)
  if sensor == "xela":
    tokens = htt_jax.encode(backbone, sensor, frames, reference=refs, pool=False)
    assert tokens.shape == (n, backbone.model.num_tokens(sensor), backbone.model.config.dim)
    np.testing.assert_allclose(tokens.mean(1), batched, rtol=1e-5, atol=1e-5)
    shared = htt_jax.encode(backbone, sensor, frames[:2], reference=refs[0])
    np.testing.assert_allclose(shared[0], batched[0], rtol=1e-5, atol=1e-5)
    # Different windows give different embeddings (the reference is not all that is seen).
    assert not np.allclose(batched[0], batched[1], atol=1e-4)


def test_bad_windows_name_the_sensor_and_expected_shape(backbone):
  optical = np.zeros((4, 24, 32, 3), np.uint8)
  ref = np.zeros((24, 32, 3), np.uint8)
  with pytest.raises(ValueError, match=r"'gsmini'.*\[\.\.\., 4, H, W, 3\] uint8.*got shape \(3, 24, 32, 3\)"):
    htt_jax.encode(backbone, "gsmini", optical[:3], reference=ref)
  with pytest.raises(ValueError, match=r"'gsmini'.*got shape \(4, 24, 32, 4\)"):
    htt_jax.encode(backbone, "gsmini", np.zeros((4, 24, 32, 4), np.uint8), reference=ref)
  with pytest.raises(TypeError, match=r"'gsmini'.*uint8.*got dtype float32"):
    htt_jax.encode(backbone, "gsmini", optical.astype(np.float32), reference=ref)
  with pytest.raises(ValueError, match=r"'gsmini'.*reference"):
    htt_jax.encode(backbone, "gsmini", optical, reference=np.zeros((24, 31, 3), np.uint8))
  with pytest.raises(ValueError, match=r"'gsmini'.*pass reference="):
    htt_jax.encode(backbone, "gsmini", optical)
  taxel = np.zeros((20, 48), np.float32)
  with pytest.raises(ValueError, match=r"'xela'.*\[\.\.\., 20, 48\] float.*got shape \(20, 47\)"):
    htt_jax.encode(backbone, "xela", taxel[:, :47], reference=np.zeros(47, np.float32))
  with pytest.raises(TypeError, match=r"'xela'.*got dtype int32"):
    htt_jax.encode(backbone, "xela", taxel.astype(np.int32), reference=np.zeros(48, np.float32))
  with pytest.raises(KeyError, match="gelsight"):
    htt_jax.encode(backbone, "gelsight", optical, reference=ref)
