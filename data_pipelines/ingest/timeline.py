"""Putting recorded samples on each sensor's nominal grid and cutting aligned windows.

Sensor s has nominal ticks origin_s + k / rate_s (seconds, episode clock). The origin (phase) is
estimated per sensor from its own timestamps, because free-running sensors do not share a phase
(a camera stamping mid-exposure sits half a period off a 200 Hz array). Each tick takes the
recorded sample nearest to it if that sample lies within the tolerance (default: half the
sensor's period), and no sample serves two ticks. This is nearest-neighbour *selection*, never
interpolation: a taxel value in the store is a value the sensor reported, bit for bit, and a tick
whose sample is missing is a gap, not a blend of its neighbours. Stored timestamps are the ticks
(de-jittered).

Windows start on ticks of the slowest sensor (the "master"), every `stride` seconds (a whole
number of master periods) from its first tick + offset, or at start times the spec lists. Each
sensor's window is its frames_per_window ticks from the first tick at or after the start (the
store's own reading rule, `hpt_store.TIME_TOLERANCE_S` included). A window is kept only if every
sensor has a sample for all of its ticks; the others are dropped and counted.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np

from data_pipelines.ingest.logs import RecordingError
from data_pipelines.ingest.spec import SpecError
from data_pipelines.store import hpt_store
from htt_jax import sensors

# Sample intervals longer than this many nominal periods (median) mean the sensor ran slower
# than its registry rate; selection cannot invent the missing samples.
_MAX_INTERVAL_RATIO = 1.5


@dataclasses.dataclass(frozen=True)
class NominalStream:
  """One sensor's recording selected onto its nominal grid.

  Attributes:
    rate_hz: nominal rate.
    origin_s: grid origin (s): tick k is at origin_s + k / rate_hz.
    first_tick, last_tick: tick range the recording spans (inclusive).
    ticks: [K] int64 covered ticks, ascending.
    samples: [K] int64 recording row chosen for each covered tick.
    times: [K] float64 seconds of the covered ticks.
    max_offset_s: largest |sample time - tick time| among the chosen samples.
  """

  rate_hz: float
  origin_s: float
  first_tick: int
  last_tick: int
  ticks: np.ndarray
  samples: np.ndarray
  times: np.ndarray
  max_offset_s: float

  @property
  def gaps(self) -> int:
    return self.span_ticks - len(self.ticks)

  @property
  def span_ticks(self) -> int:
    return self.last_tick - self.first_tick + 1

  def tick_times(self) -> np.ndarray:
    """[span_ticks] float64 times of every tick of the span, covered or not."""
    return self.origin_s + np.arange(self.first_tick, self.last_tick + 1) / self.rate_hz

  def covered(self) -> np.ndarray:
    """[span_ticks] bool: which ticks of the span have a sample."""
    mask = np.zeros(self.span_ticks, dtype=bool)
    mask[self.ticks - self.first_tick] = True
    return mask

  def span_s(self) -> tuple[float, float]:
    return (self.origin_s + self.first_tick / self.rate_hz, self.origin_s + self.last_tick / self.rate_hz)


def estimate_origin(times: np.ndarray, rate_hz: float) -> float:
  """Grid origin (s) that best fits jittered samples of a stream at `rate_hz`.

  Each sample is assigned its nearest whole tick from the first sample; the origin is the median
  residual, so jitter averages out and dropped samples do not matter.
  """
  rel = times - times[0]
  k = np.round(rel * rate_hz)
  return float(times[0] + np.median(rel - k / rate_hz))


def select_nominal(times: np.ndarray, rate_hz: float, origin_s: float | None, tolerance_s: float | None,
                   where: str, path: pathlib.Path) -> NominalStream:
  """Chooses, for each nominal tick, the nearest recorded sample within the tolerance.

  Args:
    times: [N] strictly increasing sample times, episode-clock seconds.
    rate_hz: the sensor's nominal rate.
    origin_s: grid origin (s); None: estimated from `times`.
    tolerance_s: max |sample - tick| for a tick to count as covered; None: half a period.
    where, path: for error messages.
  """
  period = 1.0 / rate_hz
  tol = 0.5 * period if tolerance_s is None else tolerance_s
  if len(times) > 1:
    interval = float(np.median(np.diff(times)))
    if interval > _MAX_INTERVAL_RATIO * period:
      raise RecordingError(
          f"{where}: {path}: samples arrive at ~{1.0 / interval:.1f} Hz, slower than the sensor's "
          f"nominal {rate_hz:g} Hz; ticks cannot be filled without inventing data (register the "
          f"sensor at its real rate)")
  origin = estimate_origin(times, rate_hz) if origin_s is None else origin_s
  # Keep tick indices small: shift the origin by whole periods to just before the first sample.
  origin += math.floor((times[0] - origin) * rate_hz) / rate_hz
  first = math.ceil((times[0] - tol - origin) * rate_hz - 1e-9)
  last = math.floor((times[-1] + tol - origin) * rate_hz + 1e-9)
  ticks = np.arange(first, last + 1, dtype=np.int64)
  tick_times = origin + ticks / rate_hz
  if len(times) > 1:
    right = np.clip(np.searchsorted(times, tick_times), 1, len(times) - 1)
  else:
    right = np.zeros(len(ticks), np.int64)
  left = np.maximum(right - 1, 0)
  pick = np.where(np.abs(times[left] - tick_times) <= np.abs(times[right] - tick_times), left, right)
  offset = np.abs(times[pick] - tick_times)
  ok = offset <= tol
  # A sample nearest to two ticks (possible beside a gap) serves only the closer one.
  order = np.lexsort((offset, pick))
  dup = np.zeros(len(ticks), bool)
  dup[order[1:]] = pick[order[1:]] == pick[order[:-1]]
  ok &= ~dup
  return NominalStream(rate_hz=rate_hz, origin_s=origin, first_tick=int(first), last_tick=int(last),
                       ticks=ticks[ok], samples=pick[ok].astype(np.int64), times=tick_times[ok],
                       max_offset_s=float(offset[ok].max()) if ok.any() else 0.0)


def _whole(value: float, what: str, where: str) -> int:
  n = round(value)
  if abs(value - n) > 1e-6:
    raise SpecError(f"{where}: {what} must be a whole number of the slowest sensor's periods, got {value:g}")
  return int(n)


@dataclasses.dataclass(frozen=True)
class WindowCut:
  """The windows of one episode.

  Attributes:
    starts: [W] float64 kept window start times (s).
    candidates: windows that fit in the time all sensors overlap.
    dropped_by_sensor: sensor -> candidate windows that sensor's gaps made unusable.
    master: the sensor whose ticks windows start on.
    outside: listed start times (spec window_starts_s) with no whole window inside the recording.
  """

  starts: np.ndarray
  candidates: int
  dropped_by_sensor: dict[str, int]
  master: str
  outside: int = 0

  @property
  def dropped(self) -> int:
    return self.candidates - len(self.starts)


def cut_windows(streams: dict[str, NominalStream], stride_s: float, offset_s: float, where: str,
                starts_s=None) -> WindowCut:
  """Cuts the windows in which every sensor has a sample for all its nominal ticks.

  Args:
    streams: sensor -> its recording on the nominal grid.
    stride_s, offset_s: windows start every stride_s from the master's first tick + offset_s.
    where: for error messages.
    starts_s: explicit candidate start times (s, episode clock) instead of the regular grid.

  Raises:
    RecordingError: if the sensors never overlap in time, or overlap for less than one window.
  """
  names = list(streams)
  master = min(names, key=lambda s: streams[s].rate_hz)  # ties keep the spec's first sensor
  lo = max(streams[s].span_s()[0] for s in names)
  hi = min(streams[s].span_s()[1] + 1.0 / streams[s].rate_hz for s in names)
  spans = ", ".join(f"{s} covers [{streams[s].span_s()[0]:.3f}, {streams[s].span_s()[1]:.3f}] s"
                    for s in names)
  if hi <= lo:
    raise RecordingError(f"{where}: sensors never overlap in time: {spans} "
                         f"(check time_offset_s / time_unit of each source)")
  if starts_s is None:
    m = streams[master]
    step = _whole(stride_s * m.rate_hz, f"window_stride_s ({stride_s:g} s at {m.rate_hz:g} Hz)", where)
    offset = _whole(offset_s * m.rate_hz, f"window_offset_s ({offset_s:g} s at {m.rate_hz:g} Hz)", where)
    if step <= 0:
      raise SpecError(f"{where}: window_stride_s must be > 0")
    k = m.first_tick + offset + step * np.arange(m.span_ticks // step + 1)
    starts = m.origin_s + k / m.rate_hz
  else:
    starts = np.asarray(starts_s, np.float64).reshape(-1)
  fits = np.ones(len(starts), bool)
  complete = {}
  for s in names:
    st, n = streams[s], sensors.get(s).frames_per_window
    # The store reads a window from the first frame at or after start - TIME_TOLERANCE_S.
    tick_times = st.tick_times()
    first = np.searchsorted(tick_times, starts - hpt_store.TIME_TOLERANCE_S, side="left")
    # A start before the sensor's recording began would get frames from later: not aligned.
    late = tick_times[np.minimum(first, st.span_ticks - 1)] - starts
    fits &= (first + n <= st.span_ticks) & (late < 1.0 / st.rate_hz)
    cover = np.concatenate([[0], np.cumsum(st.covered())])
    end = np.minimum(first + n, st.span_ticks)
    complete[s] = (cover[end] - cover[np.minimum(first, st.span_ticks)]) == n
  if not fits.any():
    if starts_s is not None and hi - lo >= sensors.WINDOW_SECONDS:
      raise RecordingError(f"{where}: none of the {len(starts)} listed window starts has a whole "
                           f"window inside the recording: {spans}")
    raise RecordingError(f"{where}: sensors overlap for only {hi - lo:.3f} s, less than one "
                         f"{sensors.WINDOW_SECONDS:g} s window: {spans}")
  keep = fits.copy()
  for s in names:
    keep &= complete[s]
  return WindowCut(starts=starts[keep], candidates=int(fits.sum()),
                   dropped_by_sensor={s: int((fits & ~complete[s]).sum()) for s in names}, master=master,
                   outside=0 if starts_s is None else int((~fits).sum()))
