"""HPT-sim taxel sensors: Xela uSkin (4x4x3, 100 Hz) and the TAC-02 stand-in (5x5x3, 200 Hz).

A taxel array is a grid of 3-axis transducers under an elastomer skin. Each taxel reads the
contact fields through a spatial kernel (the skin spreads load to neighbouring taxels):
  z      = g_z * sum K_n(r) p dA                         normal load
  (x, y) = g_t * sum K_t(r) q dA  + c * sum K_n(r) (r / sigma) p dA
                                  shear, plus the geometric crosstalk of off-centre pressure
then a per-taxel 3x3 axis mixing (manufacturing crosstalk), a first-order lag (skin
viscoelasticity), a constant offset, slow drift (random walk + a thermal ramp), white noise and
quantisation. Device constants (gains, mixing, offsets) are fixed per sensor model, so the same
physical sensor is used throughout a dataset; drift and noise are drawn per episode.

Channel layout (as the registry): channel = 3 * (cols * row + col) + axis, axis 0/1/2 = x/y/z;
x, y are the pad's axes (contact frame of `sim_contact`), z grows with pressure.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import scipy.signal

from htt_jax import sensors


@dataclasses.dataclass(frozen=True)
class TaxelModel:
  """Constants of one taxel sensor model.

  Attributes:
    name: registry name.
    rows, cols: taxel grid; pitch_mm: taxel spacing.
    kernel_sigma_mm: spread of the normal kernel; shear_sigma_mm: of the shear kernel.
    gain_z, gain_xy: output units per newton on one taxel (counts for Xela, newtons for TAC-02).
    geometric_crosstalk: x/y output per unit of off-centre normal load (relative to gain_z).
    mixing_std: std of the per-taxel 3x3 axis-mixing deviation from identity.
    lag_s: first-order time constant of the skin.
    offset_mean, offset_std: (3,) per-axis baseline offset and its spread over taxels.
    noise_std: white noise std (output units); drift_std: random-walk std per sqrt(s);
      thermal_drift: std of the per-episode common-mode (temperature) drift rate of every channel
        (output units / s).
    quantum: output resolution (0 = continuous).
    normal_stiffness, shear_stiffness: the skin's Winkler moduli, N/mm^3.
    friction_scale: multiplies the object's friction (skin material).
  """

  name: str
  rows: int
  cols: int
  pitch_mm: float
  kernel_sigma_mm: float
  shear_sigma_mm: float
  gain_z: float
  gain_xy: float
  geometric_crosstalk: float
  mixing_std: float
  lag_s: float
  offset_mean: tuple[float, float, float]
  offset_std: tuple[float, float, float]
  noise_std: float
  drift_std: float
  thermal_drift: float
  quantum: float
  normal_stiffness: float
  shear_stiffness: float
  friction_scale: float

  @property
  def rate_hz(self) -> float:
    return sensors.get(self.name).rate_hz

  @property
  def pad_mm(self) -> tuple[float, float]:
    """(width, height) of the skin: the taxel grid plus half a pitch of margin all round."""
    return (self.cols * self.pitch_mm, self.rows * self.pitch_mm)

  def taxel_centers(self) -> np.ndarray:
    """[rows * cols, 2] (x, y) mm, row-major (the channel order)."""
    xs = (np.arange(self.cols) - (self.cols - 1) / 2) * self.pitch_mm
    ys = (np.arange(self.rows) - (self.rows - 1) / 2) * self.pitch_mm
    x, y = np.meshgrid(xs, ys, indexing="xy")
    return np.stack([x.ravel(), y.ravel()], -1)


XELA = TaxelModel(
    name="xela", rows=4, cols=4, pitch_mm=4.7, kernel_sigma_mm=2.6, shear_sigma_mm=2.4,
    gain_z=260.0, gain_xy=180.0, geometric_crosstalk=0.18, mixing_std=0.06, lag_s=0.015,
    offset_mean=(0.0, 0.0, 30000.0), offset_std=(900.0, 900.0, 1500.0), noise_std=4.0,
    drift_std=2.0, thermal_drift=3.0, quantum=1.0, normal_stiffness=0.6, shear_stiffness=0.35,
    friction_scale=0.85)
TAC02 = TaxelModel(
    name="tac02", rows=5, cols=5, pitch_mm=3.5, kernel_sigma_mm=1.7, shear_sigma_mm=1.6,
    gain_z=1.0, gain_xy=1.0, geometric_crosstalk=0.08, mixing_std=0.03, lag_s=0.005,
    offset_mean=(0.0, 0.0, 0.0), offset_std=(0.03, 0.03, 0.05), noise_std=0.004,
    drift_std=0.003, thermal_drift=0.004, quantum=0.0, normal_stiffness=0.8, shear_stiffness=0.45,
    friction_scale=0.9)
MODELS = {m.name: m for m in (XELA, TAC02)}


@dataclasses.dataclass(frozen=True)
class _Device:
  """Constants of one physical unit: per-taxel gain, axis mixing and offset."""

  gain: np.ndarray     # [n, 3]
  mixing: np.ndarray   # [n, 3, 3]
  offset: np.ndarray   # [n, 3]


def device(model: TaxelModel) -> _Device:
  """The dataset's unit of this model (deterministic: seeded by the model's name)."""
  rng = np.random.default_rng(zlib.crc32(model.name.encode()))
  n = model.rows * model.cols
  gain = rng.normal(1.0, 0.08, size=(n, 3))
  mixing = np.eye(3)[None] + rng.normal(0.0, model.mixing_std, size=(n, 3, 3))
  offset = np.asarray(model.offset_mean) + rng.normal(size=(n, 3)) * np.asarray(model.offset_std)
  return _Device(gain, mixing, offset)


def kernels(model: TaxelModel, cell_xy: np.ndarray, cell_area: float) -> tuple[np.ndarray, ...]:
  """Spatial kernels [n_taxels, n_cells]: normal, shear, and the x/y geometric crosstalk.

  The normal kernel is scaled so that the taxels' kernels sum to about 1 inside the pad: then
  the z channels together read the total normal force (one gain_z per newton).
  """
  centers = model.taxel_centers()
  d = cell_xy[None, :, :] - centers[:, None, :]  # [n, c, 2]
  r2 = (d * d).sum(-1)
  norm = model.pitch_mm ** 2 / (2 * np.pi * model.kernel_sigma_mm ** 2)
  k_n = np.exp(-r2 / (2 * model.kernel_sigma_mm ** 2)) * norm * cell_area
  norm_t = model.pitch_mm ** 2 / (2 * np.pi * model.shear_sigma_mm ** 2)
  k_t = np.exp(-r2 / (2 * model.shear_sigma_mm ** 2)) * norm_t * cell_area
  k_gx = k_n * d[..., 0] / model.kernel_sigma_mm
  k_gy = k_n * d[..., 1] / model.kernel_sigma_mm
  return k_n.astype(np.float32), k_t.astype(np.float32), k_gx.astype(np.float32), k_gy.astype(np.float32)


def render(model: TaxelModel, pressure: np.ndarray, traction: np.ndarray, cell_xy: np.ndarray,
           cell_area: float, rng: np.random.Generator) -> np.ndarray:
  """Taxel frames from contact fields.

  Args:
    model: the taxel model.
    pressure: [T, c] N/mm^2 on the pad cells listed in `cell_xy`, at the sensor's rate.
    traction: [T, c, 2] N/mm^2.
    cell_xy: [c, 2] cell centres, mm.
    cell_area: mm^2.
    rng: per-episode noise / drift.

  Returns:
    [T, 3 * rows * cols] float32 frames.
  """
  dev = device(model)
  k_n, k_t, k_gx, k_gy = kernels(model, cell_xy, cell_area)
  n = len(k_n)
  normal = pressure @ np.concatenate([k_n, k_gx, k_gy]).T      # [T, 3n]: z, and x/y crosstalk
  t_len = len(pressure)
  # Contiguous [2T, c] so the shear kernel is one BLAS matmul.
  shear = (np.ascontiguousarray(traction.transpose(2, 0, 1)).reshape(2 * t_len, -1) @ k_t.T)
  sx, sy = shear[:t_len], shear[t_len:]
  z, gx, gy = normal[:, :n], normal[:, n:2 * n], normal[:, 2 * n:]
  c = model.geometric_crosstalk
  raw = np.stack([model.gain_xy * sx + c * model.gain_z * gx,
                  model.gain_xy * sy + c * model.gain_z * gy,
                  model.gain_z * z], axis=-1)                # [T, n, 3]
  raw = np.einsum("nij,tnj->tni", dev.mixing, raw * dev.gain[None])
  raw = _lag(raw, model.lag_s, model.rate_hz)
  dt = 1.0 / model.rate_hz
  walk = np.cumsum(rng.normal(0.0, model.drift_std * np.sqrt(dt), size=(t_len, n, 3)), axis=0)
  ramp = rng.normal(0.0, model.thermal_drift) * np.arange(t_len)[:, None, None] * dt
  out = raw + dev.offset[None] + walk + ramp + rng.normal(0.0, model.noise_std, size=raw.shape)
  if model.quantum > 0:
    out = np.round(out / model.quantum) * model.quantum
  return out.reshape(t_len, n * 3).astype(np.float32)


def _lag(x: np.ndarray, tau_s: float, rate_hz: float) -> np.ndarray:
  """First-order low-pass along axis 0 (starting at rest)."""
  alpha = 1.0 - np.exp(-1.0 / (tau_s * rate_hz))
  return scipy.signal.lfilter([alpha], [1.0, alpha - 1.0], x, axis=0)


def z_channels(model: TaxelModel, frames: np.ndarray) -> np.ndarray:
  """[T, rows * cols] the z (normal) channels of taxel frames [T, 3 * rows * cols]."""
  return frames.reshape(len(frames), model.rows * model.cols, 3)[..., 2]
