"""Run metrics to `metrics.jsonl` (one JSON object per logged step) and TensorBoard events."""

from __future__ import annotations

import json
from pathlib import Path


class MetricsWriter:
  def __init__(self, workdir, *, enabled: bool = True):
    self.enabled = enabled
    self.path = Path(workdir) / "metrics.jsonl"
    self._file = None
    self._tb = None
    if enabled:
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


def read_metrics(workdir) -> list[dict]:
  path = Path(workdir) / "metrics.jsonl"
  if not path.exists():
    return []
  return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
