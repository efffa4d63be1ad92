"""A store and a backbone written by earlier code (tests/fixtures/v0_layout, see its README) load
with today's: the same bytes for every window, the same embeddings, a clean validation."""

import hashlib
import json
import shutil

import numpy as np
import pytest

import htt_jax
from data_pipelines import pipeline
from data_pipelines.store import hpt_store
from data_pipelines.store.validate import validate
from tests.conftest import REPO

FIXTURE = REPO / "tests" / "fixtures" / "v0_layout"
EXPECTED = json.loads((FIXTURE / "expected.json").read_text())


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
  # A copy: opening a store never writes, but a test must not be able to change the fixture.
  return shutil.copytree(FIXTURE / "store", tmp_path_factory.mktemp("v0") / "store")


def test_old_store_reads_the_same_bytes(store_dir):
  ds = hpt_store.open_dataset(store_dir)
  ids = ds.windows("pretrain")
  assert len(ids) == EXPECTED["n_windows"]
  for wid in ids:
    w = ds.read_window(int(wid))
    digests = {s: hashlib.sha256(np.ascontiguousarray(w.frames[s]).tobytes()).hexdigest() for s in w.frames}
    assert digests == EXPECTED["windows"][str(int(wid))]


def test_old_store_validates_and_feeds_the_pipeline(store_dir):
  assert [p for p in validate(store_dir) if p.error] == []
  batches = pipeline.pretrain_dataset(store_dir, pairs=[("xela", "dtact9"), ("tac02", "gsmini")], batch_size=2,
                                     image_size=16, seed=0, cache_bytes=0)
  batch = next(iter(batches))
  assert {pair: sorted(b) for pair, b in batch.items()} == {"xela+dtact9": ["dtact9", "xela"],
                                                         "tac02+gsmini": ["gsmini", "tac02"]}
  assert batch["xela+dtact9"]["dtact9"].shape == (1, 4, 16, 16, 3)
  assert all(np.isfinite(x).all() for b in batch.values() for x in b.values())


@pytest.mark.parametrize("sensor", ["xela", "tac02", "dtact9", "gsmini"])
def test_old_backbone_gives_the_same_embeddings(store_dir, sensor):
  bb = htt_jax.load_backbone(FIXTURE / "backbone")
  want = EXPECTED["embeddings"][sensor]
  w = hpt_store.open_dataset(store_dir).read_window(want["window"])
  z = htt_jax.encode(bb, sensor, w.frames[sensor], reference=w.reference[sensor])
  np.testing.assert_allclose(z, np.asarray(want["z"]), rtol=1e-5, atol=1e-6)
