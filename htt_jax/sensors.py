"""Sensor registry: a sensor is data, not code (DESIGN §2).

Adding a sensor means adding a `SensorSpec` with `register()`; nothing else in the
library needs editing. Numbers are the paper's appendix ("Patching", "Masking ratios").
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Literal

Family = Literal["optical", "taxel"]

WINDOW_SECONDS = 0.2  # paper §4.1: tau = 0.2 s interaction window


@dataclasses.dataclass(frozen=True)
class SensorSpec:
  """One tactile sensor.

  Attributes:
    name: registry key, e.g. "gsmini".
    family: "optical" (camera images of a gel) or "taxel" (multi-channel time series).
    rate_hz: nominal frame rate in hertz.
    frame_shape: nominal raw frame shape: (H, W, 3) uint8 for optical, (C,) float for taxel.
      A store may hold another resolution (its manifest says); the pipeline resizes optical
      frames to the model's `image_size`.
    patch_time: frames per token along time (tubelet depth for optical, temporal patch for taxel).
    patch_size: spatial patch side in pixels (optical only).
    taxel_tokens: taxel only. "time" (the paper's): a token is patch_time frames of every channel;
      "taxel": a token is patch_time frames of one taxel's (x, y, z) axes, ordered (time, taxel),
      so a window's tokens are its taxels and attention and pooling run over them (needs
      channels = 3 * taxels).
    taxel_grid: taxel only, optional: (rows, cols) of the taxel array (channel = 3 * (cols * row +
      col) + axis); with taxel_tokens="taxel" the tokens' positions are placed on it (else along
      one axis).
    mae_mask_ratio: fraction of tokens masked for MAE reconstruction.
    target_mask_ratio: fraction of target tokens masked for cross-sensor prediction.
    layout: human-readable channel layout (taxel) or appearance model (optical).
    pretrain: whether pretraining sees this sensor (False for held-out "unseen" sensors).
  """

  name: str
  family: Family
  rate_hz: float
  frame_shape: tuple[int, ...]
  patch_time: int
  patch_size: int = 0
  mae_mask_ratio: float = 0.75
  target_mask_ratio: float = 0.9
  layout: str = ""
  pretrain: bool = True
  taxel_tokens: str = "time"
  taxel_grid: tuple[int, ...] = ()

  def __post_init__(self):
    if self.family not in ("optical", "taxel"):
      raise ValueError(f"sensor {self.name!r}: family must be 'optical' or 'taxel', got {self.family!r}")
    if self.family == "optical" and (len(self.frame_shape) != 3 or self.frame_shape[-1] != 3):
      raise ValueError(f"sensor {self.name!r}: optical frame_shape must be (H, W, 3), got {self.frame_shape}")
    if self.family == "taxel" and len(self.frame_shape) != 1:
      raise ValueError(f"sensor {self.name!r}: taxel frame_shape must be (C,), got {self.frame_shape}")
    if self.family == "optical" and self.patch_size <= 0:
      raise ValueError(f"sensor {self.name!r}: optical sensors need patch_size > 0")
    for key in ("mae_mask_ratio", "target_mask_ratio"):
      ratio = getattr(self, key)
      if not 0.0 < ratio < 1.0:
        raise ValueError(f"sensor {self.name!r}: {key} must be in (0, 1), got {ratio}")
    if not (isinstance(self.rate_hz, numbers.Real) and math.isfinite(self.rate_hz) and self.rate_hz > 0):
      raise ValueError(f"sensor {self.name!r}: rate_hz must be a finite number of hertz > 0, got "
                       f"{self.rate_hz!r}")
    if not (isinstance(self.patch_time, numbers.Integral) and self.patch_time >= 1):
      raise ValueError(f"sensor {self.name!r}: patch_time must be an integer >= 1 (frames per token), "
                       f"got {self.patch_time!r}")
    if self.frames_per_window < self.patch_time:
      raise ValueError(
          f"sensor {self.name!r}: rate_hz={self.rate_hz} gives {self.frames_per_window} frame(s) per "
          f"{WINDOW_SECONDS} s window, fewer than patch_time={self.patch_time}: no token fits")
    if self.frames_per_window % self.patch_time:
      raise ValueError(
          f"sensor {self.name!r}: {self.frames_per_window} frames per window is not a multiple of "
          f"patch_time={self.patch_time}")
    if self.taxel_tokens not in ("time", "taxel"):
      raise ValueError(f"sensor {self.name!r}: taxel_tokens must be 'time' or 'taxel', got {self.taxel_tokens!r}")
    if self.is_optical and (self.taxel_tokens != "time" or self.taxel_grid):
      raise ValueError(f"sensor {self.name!r}: taxel_tokens / taxel_grid are for taxel sensors")
    if self.taxel_tokens == "taxel" and self.channels % 3:
      raise ValueError(f"sensor {self.name!r}: taxel_tokens='taxel' needs (x, y, z) per taxel, "
                       f"but {self.channels} channels is not a multiple of 3")
    if self.taxel_grid and math.prod(self.taxel_grid) * 3 != self.channels:
      raise ValueError(f"sensor {self.name!r}: taxel_grid {self.taxel_grid} has {math.prod(self.taxel_grid)} "
                       f"taxels, but {self.channels} channels are {self.channels / 3:g} (x, y, z) taxels")

  @property
  def frames_per_window(self) -> int:
    """Frames in one 0.2 s window (4 optical, 20 xela, 40 tac02)."""
    return int(round(self.rate_hz * WINDOW_SECONDS))

  @property
  def channels(self) -> int:
    return self.frame_shape[-1]

  @property
  def is_optical(self) -> bool:
    return self.family == "optical"

  @property
  def taxels(self) -> int:
    """Tokens per time step with taxel_tokens="taxel" (one per (x, y, z) taxel), else 1."""
    return self.channels // 3 if self.taxel_tokens == "taxel" else 1

  def num_tokens(self, image_size: int | None = None) -> int:
    """Tokens per window; optical sensors need the model's square input side."""
    time_tokens = self.frames_per_window // self.patch_time
    if not self.is_optical:
      return time_tokens * self.taxels
    if image_size is None or image_size % self.patch_size:
      raise ValueError(f"sensor {self.name!r}: image_size {image_size} must be a multiple of {self.patch_size}")
    return time_tokens * (image_size // self.patch_size) ** 2

  def patch_dim(self) -> int:
    """Raw values per token (the decoder's output width)."""
    if self.is_optical:
      return self.patch_time * self.patch_size * self.patch_size * 3
    return self.patch_time * self.channels // self.taxels


_REGISTRY: dict[str, SensorSpec] = {}


def register(spec: SensorSpec, *, overwrite: bool = False) -> SensorSpec:
  """Adds a sensor to the registry; returns it."""
  if spec.name in _REGISTRY and not overwrite and _REGISTRY[spec.name] != spec:
    raise ValueError(f"sensor {spec.name!r} is already registered with a different spec")
  _REGISTRY[spec.name] = spec
  return spec


def get(name: str) -> SensorSpec:
  try:
    return _REGISTRY[name]
  except KeyError:
    raise KeyError(f"unknown sensor {name!r}; registered sensors: {sorted(_REGISTRY)}") from None


def names() -> list[str]:
  return sorted(_REGISTRY)


def spec_from_dict(d: dict) -> SensorSpec:
  """Inverse of `dataclasses.asdict` (JSON turns tuples into lists)."""
  d = dict(d)
  d["frame_shape"] = tuple(d["frame_shape"])
  if "taxel_grid" in d:
    d["taxel_grid"] = tuple(d["taxel_grid"])
  return SensorSpec(**d)


# Paper appendix "Patching" and "Masking ratios": optical tubelets 2x16x16 (2x196 tokens at 224),
# MAE mask 0.75 / target mask 0.90; taxel temporal patches of 4 frames, MAE 0.60 / target 0.80.
GSMINI = register(SensorSpec(
    name="gsmini", family="optical", rate_hz=20.0, frame_shape=(240, 320, 3), patch_time=2,
    patch_size=16, mae_mask_ratio=0.75, target_mask_ratio=0.90,
    layout="GelSight Mini: RGB camera under a lambertian gel, rendered with Taxim's calibration"))
DTACT9 = register(SensorSpec(
    name="dtact9", family="optical", rate_hz=20.0, frame_shape=(240, 320, 3), patch_time=2,
    patch_size=16, mae_mask_ratio=0.75, target_mask_ratio=0.90,
    layout="9DTact: white-light translucent gel, deformation seen as darkening (grey-ish RGB)"))
XELA = register(SensorSpec(
    name="xela", family="taxel", rate_hz=100.0, frame_shape=(48,), patch_time=4,
    mae_mask_ratio=0.60, target_mask_ratio=0.80, taxel_grid=(4, 4),
    layout="Xela uSkin 4x4 taxels x (x, y, z) magnetic field; channel = 3 * (4 * row + col) + axis"))
# TAC-02's channel layout is not in the paper; this stand-in is a 5x5 three-axis array.
TAC02 = register(SensorSpec(
    name="tac02", family="taxel", rate_hz=200.0, frame_shape=(75,), patch_time=4,
    mae_mask_ratio=0.60, target_mask_ratio=0.80, taxel_grid=(5, 5),
    layout="TAC-02 stand-in: 5x5 taxels x (x, y, z) force; channel = 3 * (5 * row + col) + axis"))
# Held out of pretraining: the paper's Q5 "unseen sensor" (Taxim's original GelSight calibration).
GELSIGHT = register(SensorSpec(
    name="gelsight", family="optical", rate_hz=20.0, frame_shape=(240, 320, 3), patch_time=2,
    patch_size=16, mae_mask_ratio=0.75, target_mask_ratio=0.90, pretrain=False,
    layout="GelSight (R1.5-style), rendered with Taxim's GelSight calibration; never seen in pretraining"))

# Dataset pairs (DESIGN §2): A = (xela, dtact9), B = (tac02, gsmini).
PAIRS: tuple[tuple[str, str], ...] = (("xela", "dtact9"), ("tac02", "gsmini"))


def pair_name(pair: tuple[str, ...]) -> str:
  return "+".join(pair)


def ordered_pairs(pairs=PAIRS) -> list[tuple[str, str]]:
  """The set S of the paper: both directions of every pair."""
  out = []
  for a, b in pairs:
    out += [(a, b), (b, a)]
  return out
