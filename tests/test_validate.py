"""Bad input: each fault raises naming its file or key, and the validator reports all in one run."""

import json
import shutil

import numpy as np
import pytest

from data_pipelines import pipeline
from data_pipelines import validate as validate_cli
from data_pipelines.store import hpt_store, validate, zarr_arrays
from data_pipelines.store.zarr_arrays import StoreError
from tests import store_fixtures as F


@pytest.fixture
def root(tmp_path, monkeypatch):
  F.small_chunks(monkeypatch)
  root = tmp_path / "ds"
  F.build_dataset(root, empty_slip=True)
  return root


def _frames_file(root, shard, sensor, row=0):
  path = root / "shards" / shard / "streams" / sensor / "frames"
  store = zarr_arrays.open_array(path)
  return zarr_arrays.chunk_file(str(path), store, row)


def _edit_manifest(root, fn):
  """A manifest written wrong (as by a buggy writer: its checksum matches its content)."""
  m = hpt_store.read_manifest(root)
  fn(m)
  hpt_store._write_json_atomic(root / "manifest.json", m)  # pylint: disable=protected-access


def test_sound_dataset_has_no_problems(tmp_path, monkeypatch, capsys):
  F.small_chunks(monkeypatch)
  F.build_dataset(tmp_path / "sound")
  assert validate.validate(tmp_path / "sound") == []
  assert validate_cli.main([str(tmp_path / "sound")]) == 0
  assert "0 errors" in capsys.readouterr().out


def test_missing_array_raises_naming_it(root):
  path = root / "shards" / "pretrain-0" / "streams" / "dtact9" / "frames"
  shutil.rmtree(path)
  with pytest.raises(StoreError, match=f"{path}: missing array"):
    hpt_store.open_dataset(root)


def test_truncated_chunk_file_raises_naming_it(root):
  chunk = _frames_file(root, "pretrain-0", "dtact9")
  data = open(chunk, "rb").read()
  open(chunk, "wb").write(data[:len(data) // 2])
  ds = hpt_store.open_dataset(root)  # metadata is intact; the damage shows on read
  w = ds.windows("pretrain", sensors=("dtact9",))[0]
  with pytest.raises(StoreError, match=chunk):
    ds.read_window(w)


def test_manifest_shape_disagreeing_with_arrays_raises_naming_the_key(root):
  _edit_manifest(root, lambda m: m["sensors"]["gsmini"].update(frame_shape=[48, 64, 3]))
  with pytest.raises(StoreError, match=r"shard.json: sensor 'gsmini' frames are \(24, 32, 3\), "
                                       r"manifest.json sensors.gsmini.frame_shape says \(48, 64, 3\)"):
    hpt_store.open_dataset(root)


def test_unknown_sensor_name_raises_naming_it(root, tmp_path):
  with pytest.raises(KeyError, match="manifest.json: unknown sensor 'foo'"):
    pipeline.pretrain_dataset(root, pairs=[("xela", "foo")], batch_size=2, image_size=8, seed=0)
  ep = F.make_episode(0, ("xela",))
  ep.sensors = ("xela", "foo")
  ep.frames["foo"] = ep.timestamps["foo"] = ep.reference["foo"] = np.zeros(3)
  with pytest.raises(KeyError, match="episode 'pretrain/00000': unknown sensor 'foo'"):
    hpt_store.write_shard(tmp_path / "other", "s", [ep])
  with pytest.raises(KeyError, match="pair 'xela\\+foo' names sensor 'foo'"):
    hpt_store.finalize_dataset(root, pairs=[("xela", "foo")], provenance={})


def test_empty_split_raises_naming_it(root):
  assert json.loads((root / "manifest.json").read_text())["splits"]["slip"]["windows"] == 0
  with pytest.raises(ValueError, match="manifest.json: split 'slip' fold None has no windows"):
    pipeline.task_dataset(root, split="slip", fold=None, sensor="gsmini", batch_size=2,
                          image_size=8, seed=0, shuffle=False, repeat=False)


def test_validator_reports_every_fault_in_one_run(root, capsys):
  missing = root / "shards" / "pretrain-1" / "streams" / "xela" / "timestamps"
  shutil.rmtree(missing)
  truncated = _frames_file(root, "pretrain-0", "dtact9", row=0)
  data = open(truncated, "rb").read()
  open(truncated, "wb").write(data[:len(data) - 7])
  flipped = _frames_file(root, "force", "gsmini", row=0)
  data = bytearray(open(flipped, "rb").read())
  data[len(data) // 4] ^= 1
  open(flipped, "wb").write(bytes(data))
  def edit(m):
    m["sensors"]["tac02"]["frame_shape"] = [76]
    m["pairs"].append(["xela", "foo"])
  _edit_manifest(root, edit)
  (root / "shards" / ".tmp-crashed-1-abc").mkdir()

  problems = validate.validate(root)
  text = "\n".join(map(str, problems))
  manifest = str(root / "manifest.json")
  assert f"{missing}: missing array" in text
  assert f"{truncated}: cannot read rows" in text
  assert f"{flipped}: cannot read rows" in text and "Digest mismatch" in text
  assert f"{manifest}: sensors.tac02.frame_shape (76,) disagrees with its spec (75,)" in text
  assert "streams/tac02/frames: shape is" in text  # the arrays disagree with the manifest too
  assert f"{manifest}: pairs[2] names unknown sensor 'foo'" in text
  assert f"{manifest}: splits.slip: empty split (0 windows)" in text
  assert ".tmp-crashed-1-abc: incomplete shard" in text
  assert validate_cli.main([str(root)]) == 1
  out = capsys.readouterr().out
  assert out.count("ERROR") == sum(p.error for p in problems) >= 7
