"""Fault injection, stored data: random byte flips, truncations and deletions of chunk files.

A small dataset (store_fixtures, chunks shrunk so it has hundreds of chunk files) is damaged one
random chunk file at a time. Each time, reading everything the loader reads (the window tables
at open, every window's frames and references of every sensor) must either fail with a
StoreError naming the damaged array, or return exactly the undamaged numbers; and the
validator must list the damaged file's array. tests/test_store.py and tests/test_validate.py
cover one hand-picked case of each kind; this draws them at random over every array.
"""

import json
import random
import shutil

import numpy as np
import pytest

from data_pipelines.store import hpt_store, validate
from data_pipelines.store.zarr_arrays import StoreError
from tests import store_fixtures as F

pytestmark = pytest.mark.faults

TRIALS_PER_FAULT = 8
SEED = 0


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
  with pytest.MonkeyPatch.context() as mp:
    F.small_chunks(mp)
    root = tmp_path_factory.mktemp("pristine") / "ds"
    F.build_dataset(root)
  return root, _read_everything(root)


def _read_everything(root) -> dict[str, np.ndarray]:
  """Every number the loader reads: window tables, then frames and references per sensor."""
  ds = hpt_store.open_dataset(root)
  out = {k: getattr(ds, k) for k in ("_w_first_frame", "_w_reference", "_w_wrench", "_w_slip",
                                     "_w_start_time", "_w_episode", "_w_split", "_w_fold",
                                     "_w_object_id")}
  for j, s in enumerate(ds.sensor_names):
    ids = np.flatnonzero(ds._w_first_frame[:, j] >= 0)
    out[f"frames/{s}"] = ds.read_frames(s, ids)
    out[f"reference/{s}"] = ds.read_references(s, ids)
  return out


def _chunk_files(root) -> list:
  """Every data file of every array (zarr3 keeps them under <array>/c/)."""
  return sorted(p for p in (root / "shards").rglob("*") if p.is_file() and "c" in p.relative_to(root).parts)


def _array_of(path):
  parts = path.parts
  return path.parents[len(parts) - 1 - parts.index("c")]


def _damage(path, fault: str, rng: random.Random) -> str:
  data = path.read_bytes()
  if fault == "flip":
    at = rng.randrange(len(data))
    bit = 1 << rng.randrange(8)
    path.write_bytes(data[:at] + bytes([data[at] ^ bit]) + data[at + 1:])
    return f"flip bit {bit:#04x} at byte {at} of {len(data)}"
  if fault == "truncate":
    keep = rng.randrange(len(data))
    path.write_bytes(data[:keep])
    return f"truncate {len(data)} -> {keep} bytes"
  path.unlink()
  return "delete"


@pytest.mark.parametrize("fault", ["flip", "truncate", "delete"])
def test_random_chunk_damage_is_reported_never_silent(pristine, tmp_path, fault):
  root0, expected = pristine
  files = _chunk_files(root0)
  assert len(files) > 200  # small chunks: every array spans several files
  rng = random.Random(f"{SEED}-{fault}")
  caught_on_read = 0
  for trial in range(TRIALS_PER_FAULT):
    root = tmp_path / f"t{trial}"
    shutil.copytree(root0, root)
    victim = root / rng.choice(files).relative_to(root0)
    array = _array_of(victim)
    what = f"{victim.relative_to(root)}: {_damage(victim, fault, rng)}"

    problems = [p for p in validate.validate(root) if p.error]
    assert any(p.path.startswith(str(array)) for p in problems), (what, [str(p) for p in problems])

    try:
      got = _read_everything(root)
    except StoreError as e:
      assert str(array) in str(e) and str(victim) in str(e), (what, str(e))
      caught_on_read += 1
    else:  # the damage is in data the loader does not read: what it read must be untouched
      assert sorted(got) == sorted(expected)
      for k in expected:
        assert np.array_equal(got[k], expected[k], equal_nan=got[k].dtype.kind == "f"), (what, k)
    shutil.rmtree(root)
  print(json.dumps({"fault": fault, "trials": TRIALS_PER_FAULT, "caught_on_read": caught_on_read}))
  assert caught_on_read > 0  # the draws reached data the loader reads, not only side tables


def _flip_a_digit(path, rng: random.Random) -> str:
  """Changes one digit of a JSON file: it still parses, with one number silently different."""
  text = path.read_text()
  at = rng.choice([i for i, ch in enumerate(text) if ch.isdigit()])
  digit = str((int(text[at]) + rng.randrange(1, 10)) % 10)
  path.write_text(text[:at] + digit + text[at + 1:])
  return f"digit at char {at}: {text[at]} -> {digit}"


@pytest.mark.parametrize("name", ["manifest.json", "shard.json"])
def test_a_changed_digit_in_dataset_metadata_is_an_error_naming_the_file(pristine, tmp_path, name):
  root0, _ = pristine
  rng = random.Random(f"{SEED}-{name}")
  candidates = sorted(root0.glob(name if name == "manifest.json" else f"shards/*/{name}"))
  for trial in range(TRIALS_PER_FAULT):
    root = tmp_path / f"t{trial}"
    shutil.copytree(root0, root)
    victim = root / rng.choice(candidates).relative_to(root0)
    what = _flip_a_digit(victim, rng)
    json.loads(victim.read_text())  # still valid JSON: only the checksum can tell
    with pytest.raises(StoreError, match=f"{victim}: .* does not match its sha256 checksum"):
      hpt_store.open_dataset(root)
    problems = [p for p in validate.validate(root) if p.error]
    assert any(p.path == str(victim) and "checksum" in p.message for p in problems), (what, problems)
    shutil.rmtree(root)
