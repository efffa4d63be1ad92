"""The in-memory form of one recorded or simulated episode, as handed to the HPT store writer.

Producers (the simulator, ingestion of real recordings) build `Episode`s; the store writer
(`data_pipelines.store.hpt_store`) persists them. Units: seconds, newtons, newton-metres.
"""

from __future__ import annotations

import dataclasses

import numpy as np

SPLITS = ("pretrain", "classification", "force", "slip")
FOLDS = ("train", "val", "test")
SLIP_CLASSES = ("static", "incipient", "slide")


@dataclasses.dataclass
class Episode:
  """One episode: continuous per-sensor streams plus optional labels.

  Attributes:
    episode_id: unique within the dataset, e.g. "pretrain/000123".
    split: one of SPLITS.
    fold: one of FOLDS (pretraining data is all "train").
    sensors: the sensors recorded, e.g. ("xela", "dtact9") for a paired grasp or ("gsmini",)
      for the single-sensor force/slip rig.
    frames: sensor -> [T_s, *frame_shape] (uint8 HxWx3 for optical; float32 [C] for taxel).
    timestamps: sensor -> [T_s] float64 seconds, strictly increasing, same clock for all sensors.
    reference: sensor -> one non-contact frame [*frame_shape], subtracted before the model.
    window_starts: [W] float64 start times (s) of the 0.2 s windows cut from this episode.
    object_id: classification label (index into the object list) or -1.
    object_name: human-readable object / probe name ("" if none).
    motion: "press" | "twist" | "slide" | "" .
    wrench: optional [T_w, 6] float32 (fx, fy, fz in N; tx, ty, tz in N*m) from the F/T sensor.
    wrench_timestamps: optional [T_w] float64 s.
    slip: optional [T_w] int8 per-wrench-sample slip class (index into SLIP_CLASSES).
  """

  episode_id: str
  split: str
  fold: str
  sensors: tuple[str, ...]
  frames: dict[str, np.ndarray]
  timestamps: dict[str, np.ndarray]
  reference: dict[str, np.ndarray]
  window_starts: np.ndarray
  object_id: int = -1
  object_name: str = ""
  motion: str = ""
  wrench: np.ndarray | None = None
  wrench_timestamps: np.ndarray | None = None
  slip: np.ndarray | None = None

  def __post_init__(self):
    where = f"episode {self.episode_id!r}"
    if self.split not in SPLITS:
      raise ValueError(f"{where}: split must be one of {SPLITS}, got {self.split!r}")
    if self.fold not in FOLDS:
      raise ValueError(f"{where}: fold must be one of {FOLDS}, got {self.fold!r}")
    for s in self.sensors:
      for field in ("frames", "timestamps", "reference"):
        if s not in getattr(self, field):
          raise ValueError(f"{where}: sensor {s!r} has no {field}")
      if len(self.frames[s]) != len(self.timestamps[s]):
        raise ValueError(f"{where}: sensor {s!r} has {len(self.frames[s])} frames but "
                         f"{len(self.timestamps[s])} timestamps")
      if np.any(np.diff(self.timestamps[s]) <= 0):
        raise ValueError(f"{where}: sensor {s!r} timestamps are not strictly increasing")
    if self.wrench is not None and (self.wrench_timestamps is None or
                                    len(self.wrench) != len(self.wrench_timestamps)):
      raise ValueError(f"{where}: wrench needs wrench_timestamps of the same length")
    if self.slip is not None and (self.wrench is None or len(self.slip) != len(self.wrench)):
      raise ValueError(f"{where}: slip labels must be per wrench sample")
