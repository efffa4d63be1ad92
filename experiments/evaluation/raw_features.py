"""Raw-signal features of tactile windows: the baselines a learned representation is judged by.

  stored_features   pose-invariant statistics of stored windows at full resolution
                    (`benchmarks.sim_learnability`'s softmax / ridge baselines use them);
  input_features    the same statistics of model-ready windows (resized, un-normalised back to
                    reference-subtracted units): what survives the model's input;
  feature_groups    which columns of those statistics are which kind of statistic (for asking
                    which kind carries a label: `benchmarks.sim_learnability --groups`);
  channel_features  model-ready windows summarised per channel (taxel: each channel's mean and
                    std over the window; optical: mean and std over time, pooled to 8 x 8 x 3).
"""

from __future__ import annotations

import numpy as np

from data_pipelines.store import hpt_store
from htt_jax.sensors import SensorSpec


def stored_features(ds: hpt_store.HPTDataset, sensor: str, ids: np.ndarray, batch: int = 256) -> np.ndarray:
  """[n, D] float32 raw, pose-invariant features of `sensor` for windows `ids`.

  Optical: quantiles and a log histogram of the reference-subtracted grey level (how much of the
  gel is touched and how deeply), its radial power spectrum in 8 bands (texture scale), the mean
  colour change, and how much the image changes within the window (motion).
  Taxel: sorted normal channels (load distribution without its position), total and spread of
  the load, shear magnitude, per-axis vibration energy (first differences), all in window means.
  """
  spec = ds.sensor_specs[sensor]
  out = []
  for i in range(0, len(ids), batch):
    part = ids[i:i + batch]
    x = ds.read_frames(sensor, part).astype(np.float32)
    ref = ds.read_references(sensor, part).astype(np.float32)
    d = x - ref[:, None]
    out.append(optical_features(d) if spec.is_optical else taxel_features(d))
  return np.concatenate(out).astype(np.float32)


def optical_features(d: np.ndarray) -> np.ndarray:
  n, t, h, w, _ = d.shape
  mean = d.mean(1)                                   # [n, h, w, 3]
  g = np.abs(mean).mean(-1).reshape(n, -1)           # grey change magnitude
  q = np.quantile(g, [0.5, 0.75, 0.9, 0.95, 0.99, 1.0], axis=1).T
  edges = np.array([0, 2, 4, 8, 16, 32, 64, 1e9])
  hist = np.stack([((g >= a) & (g < b)).mean(1) for a, b in zip(edges[:-1], edges[1:])], 1)
  spec = np.abs(np.fft.rfft2(mean.mean(-1))) ** 2    # [n, h, w//2+1]
  fy = np.fft.fftfreq(h)[:, None]
  fx = np.fft.rfftfreq(w)[None, :]
  radius = np.sqrt(fx ** 2 + fy ** 2)
  bands = np.linspace(0, 0.5, 9)
  power = np.stack([spec[:, (radius >= a) & (radius < b)].mean(1) for a, b in zip(bands[:-1], bands[1:])], 1)
  colour = np.concatenate([mean.mean((1, 2)), np.abs(mean).mean((1, 2))], 1)
  motion = np.abs(d[:, -1] - d[:, 0]).mean((1, 2, 3))[:, None]
  return np.concatenate([np.log1p(q), hist, np.log1p(power), colour, np.log1p(motion)], 1)


def taxel_features(d: np.ndarray) -> np.ndarray:
  n, t, c = d.shape
  v = d.reshape(n, t, c // 3, 3)
  z = v[..., 2].mean(1)                              # [n, taxels]
  zs = np.sort(z, axis=1)
  total = z.sum(1, keepdims=True)
  frac = zs / (np.abs(total) + 1e-6)
  shear = np.hypot(v[..., 0], v[..., 1]).mean(1)
  vib = np.abs(np.diff(v, axis=1)).mean((1, 2))      # [n, 3] high-frequency energy per axis
  rng_ = (v.max(1) - v.min(1)).mean(1)               # [n, 3] change within the window
  return np.concatenate([zs, frac, total, np.sort(shear, 1), np.log1p(vib), rng_], 1)


def feature_groups(spec: SensorSpec) -> dict[str, np.ndarray]:
  """{group: column indices} of `stored_features` / `input_features` for `spec`, in column order.

  Optical: quantiles (6), histogram (7), power (8 radial bands), colour (6), motion (1).
  Taxel (n taxels): sorted_load (n), load_fraction (n), total (1), shear (n), vibration (3),
  range (3)."""
  if spec.is_optical:
    widths = {"quantiles": 6, "histogram": 7, "power": 8, "colour": 6, "motion": 1}
  else:
    n = spec.frame_shape[-1] // 3
    widths = {"sorted_load": n, "load_fraction": n, "total": 1, "shear": n, "vibration": 3, "range": 3}
  ends = np.cumsum(list(widths.values()))
  return {name: np.arange(end - width, end) for (name, width), end in zip(widths.items(), ends)}


def input_features(spec: SensorSpec, x: np.ndarray, norm_stats, batch: int = 256) -> np.ndarray:
  """`stored_features`' statistics of model-ready windows x, mapped back to reference-subtracted
  units (x * std + mean)."""
  mean, std = (np.asarray(a, np.float32) for a in norm_stats)
  fn = optical_features if spec.is_optical else taxel_features
  return np.concatenate([fn(x[i:i + batch] * std + mean) for i in range(0, len(x), batch)])


def channel_features(spec: SensorSpec, x: np.ndarray) -> np.ndarray:
  """Per-channel window statistics of model-ready windows (positions kept, nothing invariant)."""
  if not spec.is_optical:
    return np.concatenate([x.mean(1), x.std(1)], -1)
  n, t, h, w, c = x.shape
  pooled = x.reshape(n, t, 8, h // 8, 8, w // 8, c).mean((3, 5))
  return np.concatenate([pooled.mean(1).reshape(n, -1), pooled.std(1).reshape(n, -1)], -1)
