"""Run metrics to `metrics.jsonl` (one JSON object per logged step) and TensorBoard events.

A run killed mid-write can leave a torn last line; a run killed after logging steps beyond its
last checkpoint leaves records that the resumed run logs again. Readers skip a torn last line;
the writer of a resumed run first cuts the file back to the steps up to the restored one, so the
file holds one record per step, each from the run that produced the final state.
"""

from __future__ import annotations

import json
from pathlib import Path

from experiments.runtime.files import write_text_atomic


class MetricsWriter:
  def __init__(self, workdir, *, enabled: bool = True, resume_step: int | None = None):
    """`resume_step`: the step training (re)starts from; records of later steps are dropped."""
    self.enabled = enabled
    self.path = Path(workdir) / "metrics.jsonl"
    self._file = None
    self._tb = None
    if enabled:
      if resume_step is not None:
        _truncate_after(self.path, resume_step)
      self._file = self.path.open("a")
      from tensorboardX import SummaryWriter  # light TensorBoard writer (no TensorFlow)
      self._tb = SummaryWriter(str(Path(workdir) / "tensorboard"), flush_secs=30)

  def write(self, step: int, metrics: dict[str, float]) -> None:
    if not self.enabled:
      return
    self._file.write(json.dumps({"step": int(step), **{k: float(v) for k, v in metrics.items()}}) + "\n")
    for k, v in metrics.items():
      self._tb.add_scalar(k.replace("->", "_to_"), float(v), int(step))  # TB tags allow no ">"

  def flush(self) -> None:
    if self.enabled:
      self._file.flush()
      self._tb.flush()

  def close(self) -> None:
    if self.enabled:
      self._file.close()
      self._tb.close()


def _records(path: Path, text: str) -> list[tuple[dict, str]]:
  """(record, its line) for each line of a metrics.jsonl text.

  A last line without its newline that is not valid JSON is a write cut short (the run was
  killed) and is skipped; any other bad line is corruption: ValueError naming file and line."""
  lines = text.split("\n")  # a complete file ends with "\n": its last element is ""
  out = []
  for i, line in enumerate(lines):
    if not line.strip():
      continue
    try:
      out.append((json.loads(line), line))
    except ValueError as e:
      if i == len(lines) - 1:
        break
      raise ValueError(f"{path}: line {i + 1} is not a JSON record ({e})") from None
  return out


def _truncate_after(path: Path, step: int) -> None:
  """Rewrites `path` without a torn last line and without records of steps after `step`."""
  if not path.exists():
    return
  text = path.read_text()
  kept = [line for rec, line in _records(path, text) if rec["step"] <= step]
  new = "".join(line + "\n" for line in kept)
  if new != text:
    write_text_atomic(path, new)


def read_metrics(workdir) -> list[dict]:
  """The records of `workdir/metrics.jsonl` (a torn last line skipped); [] if there is none."""
  path = Path(workdir) / "metrics.jsonl"
  if not path.exists():
    return []
  return [rec for rec, _ in _records(path, path.read_text())]
