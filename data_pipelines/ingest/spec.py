"""The recording spec: a YAML file naming, per episode, where each sensor's raw data lives.

A spec (see examples/recording.yaml for every key, with comments):

  name: my_rig_2025_03            # provenance; also the shard name
  root: .                         # relative paths resolve against root (itself relative to this file)
  sensor_files: [my_sensor.py]    # Python files that call htt_jax.sensors.register(...)
  sensors:                        # or register sensors inline (htt_jax.sensors.SensorSpec fields)
    - {name: press6, family: taxel, rate_hz: 50, frame_shape: [36], patch_time: 2}
  pairs: [[xela, dtact9]]         # optional; default: the sensor sets of multi-sensor episodes
  slip_params: {threshold: 8.0}   # optional data_pipelines.slip_labels.SlipLabelParams overrides
  defaults: {split: force, fold: train, reference: {first_frames: 2}, window_stride_s: 0.2}
  episodes:
    - id: press_000
      object_name: probe_p1
      object_id: 0
      motion: press
      sensors:
        gsmini: {video: ep000/gsmini.mp4, timestamps: ep000/gsmini_ts.csv}
        xela: {csv: ep000/xela.csv, time_column: t}
      ft: {csv: ep000/ft.csv, time_column: t, columns: [fx, fy, fz, tx, ty, tz]}
      slip: derive

Every key is checked: a typo is an error naming the key, the episode and the allowed keys.
Times in a source's own clock become episode-clock seconds as t * time_unit + time_offset_s.
"""

from __future__ import annotations

import dataclasses
import pathlib
import runpy
from typing import Any

import yaml

from data_pipelines import slip_labels
from data_pipelines.store import episode as episode_lib
from htt_jax import sensors

SOURCE_KINDS = ("video", "images", "csv", "npy", "npz")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
FT_SENSOR = "ft"  # the F/T log's source name in messages
SLIP_MODES = ("none", "derive", "column")

_SOURCE_KEYS = {"timestamps", "time_column", "columns", "time_key", "values_key", "time_unit",
                "time_offset_s", "tolerance_s", "grid_origin_s", "reference", "rate_hz",
                "slip_column"} | set(SOURCE_KINDS)
_EPISODE_KEYS = {"id", "split", "fold", "object_id", "object_name", "motion", "sensors", "ft", "slip",
                 "reference", "tolerance_s", "window_stride_s", "window_offset_s", "window_starts_s",
                 "time_offset_s"}
_DEFAULT_KEYS = _EPISODE_KEYS - {"id", "sensors", "ft", "window_starts_s"}
_TOP_KEYS = {"version", "name", "root", "sensor_files", "sensors", "pairs", "slip_params", "defaults",
             "episodes", "provenance"}
_REFERENCE_KEYS = {"first_frames", "frame", "time_s", "file"}


class SpecError(ValueError):
  """A recording spec or one of the files it names is invalid; the message says where."""


@dataclasses.dataclass(frozen=True)
class Reference:
  """How to pick a sensor's non-contact reference frame.

  Exactly one of: `first_frames` (mean of the first N nominal frames; the paper uses 2), `frame`
  (index into the nominal frames), `time_s` (the nominal frame nearest this episode-clock time),
  `file` (a separately captured non-contact frame: an image for optical sensors, .npy or a .txt
  line of numbers for taxel sensors).
  """

  first_frames: int | None = None
  frame: int | None = None
  time_s: float | None = None
  file: pathlib.Path | None = None


@dataclasses.dataclass(frozen=True)
class Source:
  """Where one sensor's (or the F/T sensor's) samples of one episode are.

  Attributes:
    sensor: registry name, or "ft" for the force/torque log.
    kind: one of SOURCE_KINDS.
    path: the video, image folder, CSV, NPY or NPZ file.
    timestamps: optional separate timestamps file (.csv, .txt or .npy), one time per frame.
    time_column: CSV column name (or NPY column index) holding time; None: a column named
      "t", "time", "timestamp" or "timestamps".
    columns: value columns (CSV names), in channel order; None: every other column.
    time_key / values_key: NPZ array names.
    time_scale: seconds per unit of the source's time values.
    time_offset_s: added to convert the source clock to the episode clock (seconds).
    tolerance_s: a nominal tick is covered only by a sample within this many seconds;
      None: half the sensor's nominal period.
    grid_origin_s: episode-clock time of a nominal tick; None: estimated from the timestamps.
    reference: how to pick the non-contact reference frame (None for the F/T log).
    rate_hz: F/T only: nominal rate to select samples onto; None keeps the logged samples.
    slip_column: F/T only: column holding given slip labels (slip: column).
  """

  sensor: str
  kind: str
  path: pathlib.Path
  where: str
  timestamps: pathlib.Path | None = None
  time_column: str | int | None = None
  columns: tuple[str, ...] | None = None
  time_key: str = "t"
  values_key: str = "values"
  time_scale: float = 1.0
  time_offset_s: float = 0.0
  tolerance_s: float | None = None
  grid_origin_s: float | None = None
  reference: Reference | None = None
  rate_hz: float | None = None
  slip_column: str | None = None


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
  """One episode of the spec (labels follow data_pipelines.store.episode.Episode)."""

  episode_id: str
  split: str
  fold: str
  sources: dict[str, Source]
  where: str
  ft: Source | None = None
  slip: str = "none"
  object_id: int = -1
  object_name: str = ""
  motion: str = ""
  window_stride_s: float = sensors.WINDOW_SECONDS
  window_offset_s: float = 0.0
  window_starts_s: tuple[float, ...] | None = None

  @property
  def sensors(self) -> tuple[str, ...]:
    return tuple(self.sources)


@dataclasses.dataclass(frozen=True)
class RecordingSpec:
  path: pathlib.Path
  name: str
  episodes: tuple[EpisodeSpec, ...]
  pairs: tuple[tuple[str, ...], ...]
  slip_params: slip_labels.SlipLabelParams
  registered: tuple[str, ...]  # sensors this spec registered (inline or from sensor files)
  provenance: dict[str, Any]


def _check_keys(d: Any, allowed: set[str], where: str) -> dict:
  if not isinstance(d, dict):
    raise SpecError(f"{where}: expected a mapping, got {type(d).__name__}")
  unknown = sorted(set(d) - allowed)
  if unknown:
    raise SpecError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
  return d


def _number(value, key: str, where: str, *, positive: bool = False, integer: bool = False):
  kind = int if integer else (int, float)
  if isinstance(value, bool) or not isinstance(value, kind):
    raise SpecError(f"{where}: {key} must be a{'n integer' if integer else ' number'}, got {value!r}")
  if positive and value <= 0:
    raise SpecError(f"{where}: {key} must be > 0, got {value!r}")
  return value


def _reference(d, base: pathlib.Path, where: str) -> Reference:
  d = _check_keys(d, _REFERENCE_KEYS, f"{where}: reference")
  if len(d) != 1:
    raise SpecError(f"{where}: reference needs exactly one of {sorted(_REFERENCE_KEYS)}, got {sorted(d)}")
  (key, value), = d.items()
  if key == "first_frames":
    return Reference(first_frames=_number(value, key, where, positive=True, integer=True))
  if key == "frame":
    return Reference(frame=_number(value, key, where, integer=True))
  if key == "file":
    return Reference(file=base / str(value))
  return Reference(time_s=float(_number(value, key, where)))


def register_sensors(entries, sensor_files, base: pathlib.Path, where: str) -> tuple[str, ...]:
  """Registers the spec's sensors (inline dicts and Python files); returns the names added or confirmed."""
  before = dict((n, sensors.get(n)) for n in sensors.names())
  names = []
  for i, path in enumerate(sensor_files or []):
    file = (base / path).resolve()
    if not file.is_file():
      raise SpecError(f"{where}: sensor_files[{i}]: no such file {file}")
    try:
      runpy.run_path(str(file), run_name="htt_sensor_file")
    except Exception as e:  # a user's file: report whatever it raised, with its name
      raise SpecError(f"{where}: sensor file {file} failed: {type(e).__name__}: {e}") from e
  names += [n for n in sensors.names() if before.get(n) != sensors.get(n)]
  fields = {f.name for f in dataclasses.fields(sensors.SensorSpec)}
  for i, entry in enumerate(entries or []):
    entry = dict(_check_keys(entry, fields, f"{where}: sensors[{i}]"))
    try:
      entry["frame_shape"] = tuple(entry.get("frame_shape", ()))
      spec = sensors.SensorSpec(**entry)
      sensors.register(spec)
    except (TypeError, ValueError) as e:
      raise SpecError(f"{where}: sensors[{i}] ({entry.get('name', '?')!r}): {e}") from e
    names.append(spec.name)
  return tuple(dict.fromkeys(names))


def _source(name: str, d, base: pathlib.Path, inherited: dict, where: str) -> Source:
  where = f"{where}, sensor {name!r}"
  d = _check_keys(d, _SOURCE_KEYS, where)
  kinds = [k for k in SOURCE_KINDS if k in d]
  if len(kinds) != 1:
    raise SpecError(f"{where}: give exactly one of {list(SOURCE_KINDS)}, got {kinds or 'none'}")
  kind = kinds[0]
  if name == FT_SENSOR and kind in ("video", "images"):
    raise SpecError(f"{where}: the F/T log must be csv, npy or npz, got {kind}")
  if name != FT_SENSOR:
    family = sensors.get(name).family
    if family == "optical" and kind not in ("video", "images"):
      raise SpecError(f"{where}: optical sensor needs video or images, got {kind}")
    if family == "taxel" and kind in ("video", "images"):
      raise SpecError(f"{where}: taxel sensor needs csv, npy or npz, got {kind}")
    for key in ("rate_hz", "slip_column"):
      if key in d:
        raise SpecError(f"{where}: {key} is only for the F/T log (ft:)")
  unit = d.get("time_unit", "s")
  if unit not in TIME_UNITS:
    raise SpecError(f"{where}: time_unit must be one of {sorted(TIME_UNITS)}, got {unit!r}")
  columns = d.get("columns")
  if columns is not None and (not isinstance(columns, list) or not all(isinstance(c, str) for c in columns)):
    raise SpecError(f"{where}: columns must be a list of column names")
  reference = d.get("reference", inherited.get("reference"))
  if name == FT_SENSOR and "reference" in d:
    raise SpecError(f"{where}: the F/T log has no reference frame")
  tol = d.get("tolerance_s", inherited.get("tolerance_s"))
  origin = d.get("grid_origin_s")
  rate = d.get("rate_hz")
  return Source(
      sensor=name, kind=kind, path=base / str(d[kind]), where=where,
      timestamps=base / str(d["timestamps"]) if d.get("timestamps") is not None else None,
      time_column=d.get("time_column"),
      columns=tuple(columns) if columns is not None else None,
      time_key=str(d.get("time_key", "t")), values_key=str(d.get("values_key", "values")),
      time_scale=TIME_UNITS[unit],
      time_offset_s=float(_number(d.get("time_offset_s", inherited.get("time_offset_s", 0.0)),
                                  "time_offset_s", where)),
      tolerance_s=float(_number(tol, "tolerance_s", where, positive=True)) if tol is not None else None,
      grid_origin_s=float(_number(origin, "grid_origin_s", where)) if origin is not None else None,
      reference=(_reference(reference, base, where) if reference is not None else Reference(first_frames=2))
      if name != FT_SENSOR else None,
      rate_hz=float(_number(rate, "rate_hz", where, positive=True)) if rate is not None else None,
      slip_column=d.get("slip_column"))


def _episode(i: int, d, base: pathlib.Path, defaults: dict, where: str) -> EpisodeSpec:
  d = _check_keys(d, _EPISODE_KEYS, f"{where}: episodes[{i}]")
  if "id" not in d:
    raise SpecError(f"{where}: episodes[{i}] has no id")
  episode_id = str(d["id"])
  where = f"{where}: episode {episode_id!r}"
  merged = {**defaults, **{k: v for k, v in d.items() if k not in ("sensors", "ft")}}
  split, fold = merged.get("split", "pretrain"), merged.get("fold", "train")
  if split not in episode_lib.SPLITS:
    raise SpecError(f"{where}: split must be one of {episode_lib.SPLITS}, got {split!r}")
  if fold not in episode_lib.FOLDS:
    raise SpecError(f"{where}: fold must be one of {episode_lib.FOLDS}, got {fold!r}")
  raw_sources = d.get("sensors")
  if not isinstance(raw_sources, dict) or not raw_sources:
    raise SpecError(f"{where}: sensors must map sensor names to sources")
  for name in raw_sources:
    if name == FT_SENSOR:
      raise SpecError(f"{where}: put the F/T log under ft:, not sensors:")
    try:
      sensors.get(name)
    except KeyError as e:
      raise SpecError(f"{where}: {e.args[0]} (register it with sensors: or sensor_files:)") from None
  inherited = {k: merged[k] for k in ("reference", "tolerance_s", "time_offset_s") if k in merged}
  sources = {name: _source(name, s, base, inherited, where) for name, s in raw_sources.items()}
  ft = _source(FT_SENSOR, d["ft"], base, {"time_offset_s": merged.get("time_offset_s", 0.0)}, where) \
      if d.get("ft") is not None else None
  slip = merged.get("slip", "none")
  if slip not in SLIP_MODES:
    raise SpecError(f"{where}: slip must be one of {SLIP_MODES}, got {slip!r}")
  if slip != "none" and ft is None:
    raise SpecError(f"{where}: slip: {slip} needs an F/T log (ft:)")
  if slip == "column" and not ft.slip_column:
    raise SpecError(f"{where}: slip: column needs ft.slip_column")
  starts = d.get("window_starts_s")
  if starts is not None:
    if not isinstance(starts, list) or not starts:
      raise SpecError(f"{where}: window_starts_s must be a non-empty list of start times (s)")
    starts = tuple(float(_number(x, "window_starts_s", where)) for x in starts)
  return EpisodeSpec(
      episode_id=episode_id, split=split, fold=fold, sources=sources, where=where, ft=ft, slip=slip,
      object_id=int(_number(merged.get("object_id", -1), "object_id", where, integer=True)),
      object_name=str(merged.get("object_name", "")), motion=str(merged.get("motion", "")),
      window_stride_s=float(_number(merged.get("window_stride_s", sensors.WINDOW_SECONDS),
                                    "window_stride_s", where, positive=True)),
      window_offset_s=float(_number(merged.get("window_offset_s", 0.0), "window_offset_s", where)),
      window_starts_s=starts)


def load(path: str | pathlib.Path, *, sensor_files: tuple[str, ...] = ()) -> RecordingSpec:
  """Parses and checks a spec; registers the sensors it (or `sensor_files`) define.

  Raises:
    SpecError: naming the spec file, the episode and the key that is wrong.
  """
  path = pathlib.Path(path).resolve()
  where = str(path)
  try:
    raw = yaml.safe_load(path.read_text())
  except FileNotFoundError:
    raise SpecError(f"{where}: no such spec file") from None
  except yaml.YAMLError as e:
    raise SpecError(f"{where}: not valid YAML: {e}") from None
  raw = _check_keys(raw, _TOP_KEYS, where)
  base = (path.parent / str(raw.get("root", "."))).resolve()
  registered = register_sensors(raw.get("sensors"), list(raw.get("sensor_files") or []), path.parent, where)
  registered += register_sensors(None, list(sensor_files), pathlib.Path.cwd(), "--sensor-file")
  defaults = _check_keys(raw.get("defaults") or {}, _DEFAULT_KEYS, f"{where}: defaults")
  episodes = raw.get("episodes")
  if not isinstance(episodes, list) or not episodes:
    raise SpecError(f"{where}: episodes must be a non-empty list")
  parsed = tuple(_episode(i, e, base, defaults, where) for i, e in enumerate(episodes))
  ids = [e.episode_id for e in parsed]
  duplicates = sorted({i for i in ids if ids.count(i) > 1})
  if duplicates:
    raise SpecError(f"{where}: duplicate episode ids {duplicates}")
  if raw.get("pairs") is not None:
    pairs = tuple(tuple(str(s) for s in p) for p in raw["pairs"])
    for p in pairs:
      for s in p:
        if not any(s in e.sources for e in parsed):
          raise SpecError(f"{where}: pairs names sensor {s!r}, which no episode records")
  else:
    pairs = tuple(dict.fromkeys(e.sensors for e in parsed if len(e.sensors) > 1))
  fields = {f.name for f in dataclasses.fields(slip_labels.SlipLabelParams)}
  try:
    slip_params = slip_labels.SlipLabelParams(
        **_check_keys(raw.get("slip_params") or {}, fields, f"{where}: slip_params"))
  except (TypeError, ValueError) as e:
    raise SpecError(f"{where}: slip_params: {e}") from None
  return RecordingSpec(path=path, name=str(raw.get("name", path.stem)), episodes=parsed, pairs=pairs,
                       slip_params=slip_params, registered=tuple(dict.fromkeys(registered)),
                       provenance=dict(raw.get("provenance") or {}))
