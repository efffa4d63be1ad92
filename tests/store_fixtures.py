"""Synthetic episodes for the store and pipeline tests: structured random data, tiny sizes.

Frames carry their own identity (episode number and frame index are encoded in the values), so
a test can tell exactly which frames a reader returned.
"""

from __future__ import annotations

import numpy as np

from data_pipelines.store.episode import Episode
from htt_jax import sensors

OPTICAL_SHAPE = (24, 32, 3)


def stream(sensor: str, n_frames: int, ep_index: int, rng: np.random.Generator,
           optical_shape=OPTICAL_SHAPE, t0: float = 0.0, jitter: float = 0.0):
  """(frames, timestamps, reference) of one sensor: a moving blob plus noise, ids embedded.

  `jitter` (fraction of a frame period) perturbs the timestamps as a real clock would.
  """
  spec = sensors.get(sensor)
  t = t0 + (np.arange(n_frames) + jitter * rng.uniform(-0.5, 0.5, n_frames)) / spec.rate_hz
  if spec.is_optical:
    h, w, _ = optical_shape
    yy, xx = np.mgrid[:h, :w]
    base = rng.integers(90, 110, size=(h, w, 3))
    frames = np.empty((n_frames, h, w, 3), np.uint8)
    for k in range(n_frames):
      cy, cx = h / 2 + 4 * np.sin(0.3 * k), w / 2 + 4 * np.cos(0.2 * k)
      blob = 80 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 20.0)
      img = base + blob[..., None] + rng.integers(0, 6, size=(h, w, 3))
      frames[k] = np.clip(img, 0, 255).astype(np.uint8)
      # Pixel (0, 0) says which frame this is; (0, 1) which episode.
      frames[k, 0, 0] = k % 256
      frames[k, 0, 1] = ep_index % 256
    reference = np.clip(base, 0, 255).astype(np.uint8)
  else:
    c = spec.channels
    phase = rng.uniform(0, 2 * np.pi, c)
    frames = (np.sin(2 * np.pi * 1.5 * t[:, None] + phase) + 0.05 * rng.standard_normal((n_frames, c))
              ).astype(np.float32)
    frames[:, 0] = np.arange(n_frames, dtype=np.float32)  # channel 0 = frame index
    frames[:, 1] = ep_index
    reference = (0.1 * rng.standard_normal(c)).astype(np.float32)
  return frames, t, reference


def make_episode(ep_index: int, pair=("xela", "dtact9"), *, split="pretrain", fold="train",
                 seconds=1.0, window_step=0.1, rng=None, with_wrench=False, object_id=-1,
                 optical_shape=OPTICAL_SHAPE, jitter=0.0, window_starts=None) -> Episode:
  """One episode with every sensor of `pair`; windows every `window_step` s that fit."""
  rng = rng if rng is not None else np.random.default_rng(ep_index)
  frames, timestamps, reference = {}, {}, {}
  for s in pair:
    # One extra frame so a window starting at the last start still has all its frames when
    # jittered timestamps push its first frame one later.
    n = int(round(seconds * sensors.get(s).rate_hz)) + 1
    frames[s], timestamps[s], reference[s] = stream(s, n, ep_index, rng, optical_shape,
                                                    jitter=jitter)
  last_start = seconds - sensors.WINDOW_SECONDS
  if window_starts is None:
    window_starts = np.arange(0.0, last_start + 1e-9, window_step)
  kw = {}
  if with_wrench:
    tw = np.arange(int(seconds * 500)) / 500.0
    wrench = np.stack([np.sin(tw + k) * (k + 1) for k in range(6)], axis=1).astype(np.float32)
    slip = (np.minimum(tw * 3, 2.999)).astype(np.int8)  # static, incipient, slide in thirds
    kw = dict(wrench=wrench, wrench_timestamps=tw, slip=slip)
  return Episode(
      episode_id=f"{split}/{ep_index:05d}", split=split, fold=fold, sensors=tuple(pair),
      frames=frames, timestamps=timestamps, reference=reference, window_starts=window_starts,
      object_id=object_id, object_name=f"obj{object_id}" if object_id >= 0 else "",
      motion="press", **kw)


PAIRS = [("xela", "dtact9"), ("tac02", "gsmini")]


def build_dataset(root, *, pretrain_episodes_count=4, jitter=0.3, empty_slip=False) -> list[Episode]:
  """A small finalized dataset with every split; returns the episodes written.

  Shards: two of pretraining (pairs A and B alternating), one of paired classification
  episodes (object ids, train/test folds), one of single-sensor force/slip episodes with
  wrench and slip labels (gsmini and xela). `empty_slip` adds a slip episode with no windows.
  """
  from data_pipelines.store import hpt_store
  half = pretrain_episodes_count // 2
  pre = [make_episode(i, PAIRS[i % 2], jitter=jitter) for i in range(pretrain_episodes_count)]
  cls = [make_episode(100 + i, PAIRS[i % 2], split="classification",
                      fold=("train", "test")[i // 2 % 2], object_id=i % 3, jitter=jitter)
         for i in range(4)]
  force = [make_episode(200 + i, (("gsmini",), ("xela",))[i % 2], split="force",
                        fold=("train", "test")[i // 2], with_wrench=True, jitter=jitter)
           for i in range(4)]
  if empty_slip:
    force.append(make_episode(300, ("gsmini",), split="slip", with_wrench=True,
                              window_starts=np.zeros(0)))
  hpt_store.write_shard(root, "pretrain-0", iter(pre[:half]))
  hpt_store.write_shard(root, "pretrain-1", (e for e in pre[half:]))
  hpt_store.write_shard(root, "classification", cls)
  hpt_store.write_shard(root, "force", force)
  hpt_store.finalize_dataset(root, pairs=PAIRS, provenance={"source": "tests/store_fixtures.py"})
  return pre + cls + force


def small_chunks(monkeypatch):
  """Shrinks chunks and shard files so test windows cross both kinds of boundary."""
  from data_pipelines.store import zarr_arrays
  monkeypatch.setattr(zarr_arrays, "INNER_CHUNK_BYTES", 4096)
  monkeypatch.setattr(zarr_arrays, "SHARD_FILE_BYTES", 16384)


def pretrain_episodes(first: int, count: int, **kw):
  """`count` pretraining episodes alternating pair A and pair B (a generator)."""
  for i in range(first, first + count):
    pair = sensors.PAIRS[i % 2]
    yield make_episode(i, pair, **kw)
