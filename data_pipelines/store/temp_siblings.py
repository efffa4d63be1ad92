"""Hidden temp folders that a writer builds in and renames into place, and their clean-up.

A dataset (or shard) is written into `PARENT/{prefix}{pid}-{host}-{random}` and renamed to its
final name only when complete, so a reader never sees half of one. A SIGKILLed writer cannot
remove its temp folder; the next writer of the same output, asking `new` for its own, first
deletes the temp folders of writers on this host whose process no longer exists. Those of a
live writer (a concurrent run) and of other hosts (a shared file system) are left alone.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import uuid
from pathlib import Path


def _host() -> str:
  return re.sub(r"[^A-Za-z0-9._-]", "_", socket.gethostname()) or "host"


def new(parent, prefix: str) -> Path:
  """A fresh temp path `parent/{prefix}{pid}-{host}-{random}` (not created), after removing the
  ones of the same prefix that killed writers on this host left (`remove_dead`)."""
  remove_dead(parent, prefix)
  return Path(parent) / f"{prefix}{os.getpid()}-{_host()}-{uuid.uuid4().hex[:8]}"


def _alive(pid: int) -> bool:
  if pid == os.getpid():
    return True
  try:
    os.kill(pid, 0)  # signal 0: only checks that the process exists
  except ProcessLookupError:
    return False
  except PermissionError:  # exists, owned by another user
    return True
  return True


def remove_dead(parent, prefix: str) -> list[Path]:
  """Deletes `parent`'s temp paths made by `new(parent, prefix)` in processes of this host that
  have exited; returns them."""
  pattern = re.compile(re.escape(prefix) + r"(\d+)-" + re.escape(_host()) + r"-[0-9a-f]{8}")
  try:
    entries = list(Path(parent).iterdir())
  except FileNotFoundError:
    return []
  removed = []
  for path in entries:
    match = pattern.fullmatch(path.name)
    if match and not _alive(int(match.group(1))):
      if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
      else:
        path.unlink(missing_ok=True)
      removed.append(path)
  return removed
