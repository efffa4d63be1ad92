"""Synthetic episodes for the store and pipeline tests: structured random data, tiny sizes.

Frames carry their own identity (episode number and frame index are encoded in the values), so
a test can tell exactly which frames a reader returned.
"""

from __future__ import annotations

import numpy as np

from data_pipelines.episode import Episode
from htt_jax import sensors

OPTICAL_SHAPE = (24, 32, 3)


def stream(sensor: str, n_frames: int, ep_index: int, rng: np.random.Generator,
           optical_shape=OPTICAL_SHAPE, t0: float = 0.0):
  """(frames, timestamps, reference) of one sensor: a moving blob plus noise, ids embedded."""
  spec = sensors.get(sensor)
  t = t0 + np.arange(n_frames) / spec.rate_hz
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
                 optical_shape=OPTICAL_SHAPE) -> Episode:
  """One episode with every sensor of `pair`; windows every `window_step` s that fit."""
  rng = rng if rng is not None else np.random.default_rng(ep_index)
  frames, timestamps, reference = {}, {}, {}
  for s in pair:
    n = int(round(seconds * sensors.get(s).rate_hz))
    frames[s], timestamps[s], reference[s] = stream(s, n, ep_index, rng, optical_shape)
  last_start = seconds - sensors.WINDOW_SECONDS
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


def pretrain_episodes(first: int, count: int, **kw):
  """`count` pretraining episodes alternating pair A and pair B (a generator)."""
  for i in range(first, first + count):
    pair = sensors.PAIRS[i % 2]
    yield make_episode(i, pair, **kw)
