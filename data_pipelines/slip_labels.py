"""Per-frame slip labels from a 6-D wrench: the paper's Page-CUSUM procedure (appendix).

The procedure ("Slip Detection Labeling"):
  1. friction-coefficient series mu(t) = sqrt(fx^2 + fy^2) / (|fz| + eps), eps = 1e-3;
  2. standardise mu with the mean / std of the first 10 % of frames (quasi-static contact);
  3. two-sided Page CUSUM on the standardised signal z(t);
  4. class 2 (gross slip) is triggered when the upper statistic exceeds the threshold h for
     `min_consecutive` consecutive frames; class 1 (incipient) covers the `incipient_frames`
     frames immediately preceding the slide; every other frame is class 0 (static).

Choices the paper leaves open, taken here (each is a `SlipLabelParams` field or documented):
  * Onset of the slide. By default (`onset="changepoint"`) it is Page's change-point estimate:
    the shift happened after the upper statistic last left zero and no later than the trigger;
    within that span the onset is the maximum-likelihood step from the baseline (z = 0) to the
    level seen over the trigger run (Page's estimate with its reference matched to the shift,
    which stops noise that kept the statistic just above zero from pulling the onset early).
    It does not depend on the detection delay. `onset="trigger"` is the literal reading: the
    first frame of the run above h. Either way incipient frames are the ones just before onset.
  * End of a slide (`slide_can_end=True`). Once sliding, a lower statistic mirrored on the upper
    one, L(t) = max(0, L(t-1) + k - z(t)), gathers evidence that mu has fallen back to within k
    standard deviations of the baseline; when it exceeds h for `min_consecutive` frames the slide
    ends at its own change-point estimate and detection restarts (a later slip is labelled again).
    With `slide_can_end=False` a slide persists to the end of the episode (or to contact loss).
  * No contact. Frames with |fz| < `min_normal_force` have no meaningful friction ratio (it is
    shear noise over eps); they are static, they reset both statistics, they end a slide, and
    they are left out of the baseline. The baseline is the contact frames among the first 10 %
    of frames; if fewer than two of those are in contact it is the first 10 % of the contact
    frames (at least two). For an episode in contact throughout this is exactly the paper's.
  * A zero baseline std (noise-free signals) is floored at `min_std` (friction-coefficient units).

mu is dimensionless, so the labels do not change when the whole wrench is scaled (as long as
|fz| stays well above eps and `min_normal_force`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np

STATIC, INCIPIENT, SLIDE = 0, 1, 2  # indices into data_pipelines.store.episode.SLIP_CLASSES


@dataclasses.dataclass(frozen=True)
class SlipLabelParams:
  """Every parameter of the labeller, in one place.

  Attributes:
    baseline_fraction: leading fraction of frames whose mu gives the baseline mean / std (paper: 0.1).
    eps: added to |fz| in the friction ratio, newtons (paper: 1e-3).
    drift: CUSUM reference value k, in baseline standard deviations. k = 1 targets shifts of
      2 sigma or more; gross slip moves mu by tens of sigma, and k = 1 keeps pure noise from
      ever accumulating (in-control average run length > 1e7 frames with h = 8).
    threshold: CUSUM decision threshold h, in baseline standard deviations.
    min_consecutive: frames the upper statistic must stay above h before a slide is declared.
    incipient_frames: frames immediately preceding a slide onset labelled incipient.
    min_normal_force: |fz| below this (newtons) means no contact: label static.
    min_std: floor on the baseline std of mu (dimensionless), so constant baselines do not
      divide by zero.
    onset: "changepoint" (Page's change-point estimate, see the module docstring) or "trigger"
      (first frame of the run above h).
    slide_can_end: whether the lower statistic can end a slide when mu falls back to baseline.
  """

  baseline_fraction: float = 0.1
  eps: float = 1e-3
  drift: float = 1.0
  threshold: float = 8.0
  min_consecutive: int = 3
  incipient_frames: int = 5
  min_normal_force: float = 0.05
  min_std: float = 1e-3
  onset: Literal["changepoint", "trigger"] = "changepoint"
  slide_can_end: bool = True

  def __post_init__(self):
    if not 0.0 < self.baseline_fraction <= 1.0:
      raise ValueError(f"SlipLabelParams.baseline_fraction must be in (0, 1], got {self.baseline_fraction}")
    for key in ("eps", "threshold", "min_std"):
      if not getattr(self, key) > 0:
        raise ValueError(f"SlipLabelParams.{key} must be > 0, got {getattr(self, key)}")
    if self.drift < 0 or self.min_normal_force < 0:
      raise ValueError("SlipLabelParams.drift and min_normal_force must be >= 0")
    if self.min_consecutive < 1 or self.incipient_frames < 0:
      raise ValueError("SlipLabelParams.min_consecutive must be >= 1 and incipient_frames >= 0")
    if self.onset not in ("changepoint", "trigger"):
      raise ValueError(f"SlipLabelParams.onset must be 'changepoint' or 'trigger', got {self.onset!r}")


def _check_wrench(wrench: np.ndarray, where: str) -> np.ndarray:
  wrench = np.asarray(wrench, dtype=np.float64)
  if wrench.ndim != 2 or wrench.shape[1] != 6:
    raise ValueError(f"{where}: wrench must be [T, 6] (fx, fy, fz, tx, ty, tz), got shape {wrench.shape}")
  bad = ~np.isfinite(wrench).all(axis=1)
  if bad.any():
    raise ValueError(f"{where}: wrench has non-finite values at {int(bad.sum())} frames "
                     f"(first at frame {int(np.argmax(bad))})")
  return wrench


def contact_mask(wrench: np.ndarray, min_normal_force: float = SlipLabelParams.min_normal_force) -> np.ndarray:
  """[T] bool: frames in contact, |fz| >= min_normal_force (newtons)."""
  wrench = _check_wrench(wrench, "contact_mask")
  return np.abs(wrench[:, 2]) >= min_normal_force


def friction_coefficient(wrench: np.ndarray, eps: float = SlipLabelParams.eps) -> np.ndarray:
  """[T] float64 mu(t) = sqrt(fx^2 + fy^2) / (|fz| + eps) (dimensionless)."""
  wrench = _check_wrench(wrench, "friction_coefficient")
  return np.hypot(wrench[:, 0], wrench[:, 1]) / (np.abs(wrench[:, 2]) + eps)


def standardize(mu: np.ndarray, contact: np.ndarray, params: SlipLabelParams) -> np.ndarray:
  """[T] z-scores of mu against the quasi-static baseline (see module docstring); 0 off contact."""
  t = len(mu)
  head = np.zeros(t, dtype=bool)
  head[:max(2, math.ceil(params.baseline_fraction * t))] = True
  base = np.flatnonzero(head & contact)
  if len(base) < 2:
    in_contact = np.flatnonzero(contact)
    base = in_contact[:max(2, math.ceil(params.baseline_fraction * len(in_contact)))]
  mean, std = mu[base].mean(), max(mu[base].std(), params.min_std)
  return np.where(contact, (mu - mean) / std, 0.0)


def page_cusum(z: np.ndarray, drift: float) -> tuple[np.ndarray, np.ndarray]:
  """Textbook two-sided Page CUSUM of a standardised signal, for diagnostics.

  Returns:
    (upper [T], lower [T]): upper(t) = max(0, upper(t-1) + z(t) - k) rises when z > k;
    lower(t) = max(0, lower(t-1) - z(t) - k) rises when z < -k.
  """
  upper, lower = np.zeros(len(z)), np.zeros(len(z))
  u = l = 0.0
  for i, zi in enumerate(np.asarray(z, dtype=np.float64).tolist()):
    u, l = max(0.0, u + zi - drift), max(0.0, l - zi - drift)
    upper[i], lower[i] = u, l
  return upper, lower


def _change_point(z: list[float], first: int, last: int, before: float, after: float) -> int:
  """Maximum-likelihood frame in [first, last] where the mean of z moves from `before` to `after`.

  For a Gaussian mean shift this is argmax_tau sum_{t >= tau} (z_t - mid) * sign(after - before),
  mid = (before + after) / 2: Page's estimate with the reference value matched to the shift.
  """
  mid, sign = 0.5 * (before + after), 1.0 if after >= before else -1.0
  best, best_score, score = last, -math.inf, 0.0
  for tau in range(last, first - 1, -1):
    score += sign * (z[tau] - mid)
    if score > best_score:
      best, best_score = tau, score
  return best


def slide_segments(z: np.ndarray, contact: np.ndarray, params: SlipLabelParams) -> list[tuple[int, int]]:
  """Detects slides on the standardised signal.

  Args:
    z: [T] standardised friction coefficient.
    contact: [T] bool contact mask.
    params: the labeller's parameters.

  Returns:
    [(onset, end)] frame ranges [onset, end) of gross slip, in time order, non-overlapping.
  """
  k, h, need = params.drift, params.threshold, params.min_consecutive
  zs = np.asarray(z, dtype=np.float64).tolist()
  segments = []
  sliding = False
  stat, last_zero, run, onset = 0.0, -1, 0, 0
  for i, touching in enumerate(np.asarray(contact).tolist()):
    if not touching:  # no contact: no friction, no slide; restart detection
      if sliding:
        segments.append((onset, i))
      sliding, stat, last_zero, run = False, 0.0, i, 0
      continue
    # Static: evidence that mu rose (z - k). Sliding: evidence that mu fell back (k - z).
    stat = max(0.0, stat + (zs[i] - k if not sliding else k - zs[i]))
    if stat == 0.0:
      last_zero = i
    run = run + 1 if stat > h else 0
    if run < need:
      continue
    trigger = i - need + 1
    change = trigger
    if params.onset == "changepoint":
      # The shift happened after the statistic last left zero and no later than the trigger.
      level_after = float(np.mean(zs[trigger:i + 1]))
      level_before = 0.0 if not sliding else float(np.mean(zs[onset:last_zero + 1] or zs[onset:trigger]))
      change = _change_point(zs, last_zero + 1, trigger, level_before, level_after)
    if not sliding:
      onset, sliding = change, True
    elif params.slide_can_end:
      segments.append((onset, change))
      sliding = False
    else:
      continue
    stat, last_zero, run = 0.0, i, 0
  if sliding:
    segments.append((onset, len(zs)))
  return segments


def label_slip(wrench: np.ndarray, params: SlipLabelParams | None = None, *, where: str = "label_slip") -> np.ndarray:
  """Per-frame slip classes from a wrench.

  Args:
    wrench: [T, 6] (fx, fy, fz in N; tx, ty, tz in N*m), one row per F/T sample.
    params: labeller parameters (defaults: `SlipLabelParams()`).
    where: prefix of error messages (e.g. the episode id).

  Returns:
    [T] int8: 0 static, 1 incipient, 2 slide (data_pipelines.store.episode.SLIP_CLASSES).
  """
  params = params or SlipLabelParams()
  wrench = _check_wrench(wrench, where)
  labels = np.zeros(len(wrench), dtype=np.int8)
  contact = np.abs(wrench[:, 2]) >= params.min_normal_force
  if contact.sum() < 2:
    return labels
  z = standardize(friction_coefficient(wrench, params.eps), contact, params)
  previous_end = 0
  for onset, end in slide_segments(z, contact, params):
    # Incipient frames precede the onset but never reach back into the previous slide.
    first = max(previous_end, onset - params.incipient_frames)
    labels[first:onset] = INCIPIENT
    labels[onset:end] = SLIDE
    previous_end = end
  labels[~contact] = STATIC
  return labels
