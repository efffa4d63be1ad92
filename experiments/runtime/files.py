"""Atomic file writes for what programs leave behind (reports, figures, metrics, benchmark JSON):
readers see the old file or the new one, never a partial one."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


def write_bytes_atomic(path, data: bytes) -> Path:
  """Writes `data` to a temporary sibling and renames it to `path`: readers see old or new."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
  tmp.write_bytes(data)
  os.replace(tmp, path)
  return path


def write_text_atomic(path, text: str) -> Path:
  return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path, obj) -> Path:
  return write_text_atomic(path, json.dumps(obj, indent=1, default=_json_default))


def _json_default(o):
  if isinstance(o, np.ndarray):
    return o.tolist()
  if isinstance(o, (np.floating, np.integer)):
    return o.item()
  raise TypeError(f"not JSON serialisable: {type(o).__name__}")
