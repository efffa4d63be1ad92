"""Readers for logged time series: CSV, NPY and NPZ files with a time column, and timestamps files.

Every reader returns episode-clock seconds and values as read (no resampling), after checking
what a log can get wrong: missing columns, ragged rows, non-numbers, NaN/Inf, times that do not
increase. Each error names the file (the caller's `where` adds episode and sensor).
"""

from __future__ import annotations

import csv
import pathlib

import numpy as np

from data_pipelines.ingest.spec import Source, SpecError

TIME_COLUMN_NAMES = ("t", "time", "timestamp", "timestamps", "time_s")


class RecordingError(ValueError):
  """A raw recording file is unusable; the message names the file, the episode and the problem."""


def _fail(where: str, path: pathlib.Path, what: str):
  raise RecordingError(f"{where}: {path}: {what}")


def check_times(times: np.ndarray, where: str, path: pathlib.Path) -> np.ndarray:
  """Returns times as float64 after checking they are finite and strictly increasing."""
  times = np.asarray(times, dtype=np.float64)
  if times.ndim != 1 or len(times) == 0:
    _fail(where, path, f"expected a non-empty 1-D time series, got shape {times.shape}")
  bad = ~np.isfinite(times)
  if bad.any():
    _fail(where, path, f"time is NaN or infinite at row {int(np.argmax(bad))}")
  steps = np.diff(times)
  if (steps <= 0).any():
    i = int(np.argmax(steps <= 0)) + 1
    verb = "goes backwards" if steps[i - 1] < 0 else "repeats"
    _fail(where, path, f"timestamps go backwards: time {verb} at row {i} "
                       f"({times[i]:.6f} s after {times[i - 1]:.6f} s)")
  return times


def _read_csv_table(path: pathlib.Path, where: str) -> tuple[list[str], np.ndarray]:
  """Header and [N, K] float64 body of a comma-separated file; names the first bad cell."""
  if not path.is_file():
    _fail(where, path, "no such file")
  with path.open(newline="") as f:
    header = next(csv.reader(f), None)
  if not header or not any(c.strip() for c in header):
    _fail(where, path, "empty file")
  header = [c.strip() for c in header]
  if all(_is_number(c) for c in header):
    _fail(where, path, "has no header row (the first row must name the columns)")
  try:  # fast path; the slow one below exists to say which cell is wrong
    body = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64, ndmin=2)
    if body.shape[1] == len(header) or body.size == 0:
      return header, body.reshape(-1, len(header))
  except ValueError:
    pass
  with path.open(newline="") as f:
    rows = list(csv.reader(f))[1:]
  body = []
  for i, row in enumerate(rows, start=2):
    if not row:
      continue
    if len(row) != len(header):
      _fail(where, path, f"line {i} has {len(row)} fields, the header has {len(header)} (missing columns?)")
    values = []
    for j, cell in enumerate(row):
      cell = cell.strip()
      try:
        values.append(float(cell) if cell else np.nan)
      except ValueError:
        _fail(where, path, f"line {i}, column {header[j]!r}: {cell!r} is not a number")
    body.append(values)
  return header, np.asarray(body, dtype=np.float64).reshape(-1, len(header))


def _is_number(text: str) -> bool:
  try:
    float(text)
    return True
  except ValueError:
    return False


def _check_finite(values: np.ndarray, names: list[str], where: str, path: pathlib.Path, row_offset: int):
  bad = ~np.isfinite(values)
  if bad.any():
    row, col = np.argwhere(bad)[0]
    _fail(where, path, f"{int(bad.sum())} NaN/empty/infinite values; first at line {row + row_offset}, "
                       f"column {names[col]!r}")


def _time_column_index(header: list[str], time_column, where: str, path: pathlib.Path) -> int:
  if time_column is None:
    for name in TIME_COLUMN_NAMES:
      if name in header:
        return header.index(name)
    _fail(where, path, f"no time column: name one with time_column (header: {header})")
  if isinstance(time_column, int):
    if not 0 <= time_column < len(header):
      _fail(where, path, f"time_column {time_column} out of range for {len(header)} columns")
    return time_column
  if time_column not in header:
    _fail(where, path, f"missing time column {time_column!r} (header: {header})")
  return header.index(time_column)


def read_csv(src: Source, channels: int | None) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
  """Reads a CSV log.

  Args:
    src: the source (its `columns`, `time_column`, time unit and offset).
    channels: expected number of value columns, or None to accept any.

  Returns:
    (times [N] float64 episode-clock seconds, values [N, C] float64, extra {column: [N]} for
    `src.slip_column` when set).
  """
  header, body = _read_csv_table(src.path, src.where)
  t_index = _time_column_index(header, src.time_column, src.where, src.path)
  extra_names = [src.slip_column] if src.slip_column else []
  if src.columns is not None:
    missing = [c for c in list(src.columns) + extra_names if c not in header]
    if missing:
      _fail(src.where, src.path, f"missing columns {missing} (header: {header})")
    names = list(src.columns)
  else:
    names = [c for i, c in enumerate(header) if i != t_index and c not in extra_names]
  if channels is not None and len(names) != channels:
    _fail(src.where, src.path, f"{len(names)} value columns, the sensor has {channels} channels "
                               f"(list them with columns:)")
  if len(body) == 0:
    _fail(src.where, src.path, "has a header but no rows")
  index = [header.index(c) for c in names]
  values = body[:, index]
  _check_finite(body[:, [t_index]], [header[t_index]], src.where, src.path, 2)
  _check_finite(values, names, src.where, src.path, 2)
  times = check_times(body[:, t_index] * src.time_scale + src.time_offset_s, src.where, src.path)
  extra = {}
  for name in extra_names:
    column = body[:, header.index(name)]
    _check_finite(column[:, None], [name], src.where, src.path, 2)
    extra[name] = column
  return times, values, extra


def read_array(src: Source, channels: int | None) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
  """Reads an NPY ([N, 1 + C], time in column `time_column` (default 0), or values with a separate
  `timestamps` file) or NPZ (arrays `time_key` [N] and `values_key` [N, C]) log; as `read_csv`."""
  if not src.path.is_file():
    _fail(src.where, src.path, "no such file")
  try:
    loaded = np.load(src.path, allow_pickle=False)
  except (ValueError, OSError) as e:
    _fail(src.where, src.path, f"cannot read as {src.kind.upper()}: {e}")
  if src.kind == "npz":
    keys = list(loaded.keys())
    for key in (src.time_key, src.values_key):
      if key not in keys:
        _fail(src.where, src.path, f"missing array {key!r} (has {keys}; set time_key / values_key)")
    raw_times, values = loaded[src.time_key], loaded[src.values_key]
  elif src.timestamps is not None:
    values, raw_times = loaded, None
  else:
    if loaded.ndim != 2 or loaded.shape[1] < 2:
      _fail(src.where, src.path, f"expected [N, 1 + C] with a time column, got shape {loaded.shape}")
    t_index = 0 if src.time_column is None else src.time_column
    if not isinstance(t_index, int) or not 0 <= t_index < loaded.shape[1]:
      _fail(src.where, src.path, f"time_column must be a column index < {loaded.shape[1]}, got {t_index!r}")
    raw_times, values = loaded[:, t_index], np.delete(loaded, t_index, axis=1)
  values = np.asarray(values, dtype=np.float64)
  if values.ndim == 1:
    values = values[:, None]
  if values.ndim != 2:
    _fail(src.where, src.path, f"values must be [N, C], got shape {values.shape}")
  if channels is not None and values.shape[1] != channels:
    _fail(src.where, src.path, f"{values.shape[1]} value columns, the sensor has {channels} channels")
  _check_finite(values, [f"#{i}" for i in range(values.shape[1])], src.where, src.path, 0)
  if raw_times is None:
    times = read_timestamps(src, len(values))
  else:
    if len(raw_times) != len(values):
      _fail(src.where, src.path, f"{len(raw_times)} times for {len(values)} samples")
    times = check_times(np.asarray(raw_times, np.float64) * src.time_scale + src.time_offset_s,
                        src.where, src.path)
  return times, values, {}


def read_log(src: Source, channels: int | None):
  """CSV, NPY or NPZ log -> (times [N] s, values [N, C] float64, extra columns)."""
  if src.kind == "csv":
    return read_csv(src, channels)
  if src.kind in ("npy", "npz"):
    return read_array(src, channels)
  raise SpecError(f"{src.where}: {src.kind} is not a log format")


def read_timestamps(src: Source, count: int) -> np.ndarray:
  """The separate timestamps file of `src` (.csv with a header, .txt one per line, or .npy).

  Returns:
    [count] float64 episode-clock seconds.
  """
  path = src.timestamps
  if path is None or not path.is_file():
    _fail(src.where, path, "no such timestamps file")
  if path.suffix == ".csv":
    header, body = _read_csv_table(path, src.where)
    index = _time_column_index(header, src.time_column, src.where, path) if len(header) > 1 else 0
    raw = body[:, index]
  elif path.suffix == ".npy":
    raw = np.load(path, allow_pickle=False).reshape(-1)
  else:
    try:
      raw = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as e:
      _fail(src.where, path, f"not one number per line: {e}")
  if len(raw) != count:
    _fail(src.where, path, f"{len(raw)} timestamps for {count} frames in {src.path}")
  return check_times(raw * src.time_scale + src.time_offset_s, src.where, path)
