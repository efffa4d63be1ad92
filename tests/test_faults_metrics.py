"""Fault injection, run metrics: a run killed while writing or after its last checkpoint.

A SIGKILL can cut metrics.jsonl's last line short, and the steps a killed run logged after its
last complete checkpoint are trained and logged again by the resumed run. Readers (and the loss
plot at the end of a run) must skip a torn last line but still refuse corruption elsewhere, and
a resumed run's writer must leave one record per step. (The ten-kill test in test_faults_kill.py
checks the same end to end: one record per step after ten kills.)
"""

import json

import pytest

from experiments.training import figures
from experiments.training.metrics_writer import MetricsWriter, read_metrics

pytestmark = pytest.mark.faults


def _record(step: int) -> dict:
  return {"step": step, "loss": 1.0 / step, "mae/xela": 0.5, "align/xela->dtact9": 0.25,
          "alpha": 0.0, "lr": 1e-3}


def _write(workdir, steps, tail: str = "") -> None:
  text = "".join(json.dumps(_record(s)) + "\n" for s in steps)
  (workdir / "metrics.jsonl").write_text(text + tail)


def _torn(step: int) -> str:
  line = json.dumps(_record(step))
  return line[:len(line) // 2]  # killed halfway through the write: no newline


def test_a_torn_last_line_is_skipped_and_the_loss_plot_still_made(tmp_path):
  _write(tmp_path, [1, 2, 3], _torn(4))
  records = read_metrics(tmp_path)
  assert [r["step"] for r in records] == [1, 2, 3]
  assert figures.save_loss_curves(tmp_path / "loss_curves.png", records).is_file()


def test_a_corrupt_line_before_the_last_is_an_error_naming_file_and_line(tmp_path):
  _write(tmp_path, [1, 2, 3])
  lines = (tmp_path / "metrics.jsonl").read_text().splitlines(keepends=True)
  lines[1] = _torn(2) + "\n"  # the newline after it: not a torn tail, a damaged file
  (tmp_path / "metrics.jsonl").write_text("".join(lines))
  with pytest.raises(ValueError, match=r"metrics\.jsonl: line 2 is not a JSON record"):
    read_metrics(tmp_path)
  with pytest.raises(ValueError, match=r"metrics\.jsonl: line 2 is not a JSON record"):
    MetricsWriter(tmp_path, resume_step=3)


@pytest.mark.parametrize("torn", [False, True], ids=["complete_tail", "torn_tail"])
def test_a_resumed_writer_leaves_one_record_per_step(tmp_path, torn):
  """Killed at step 6 (maybe mid-write) with its last checkpoint at step 4: the resumed run
  logs 5..8 again; the file then holds steps 1..8 once each, every line whole."""
  _write(tmp_path, range(1, 7), _torn(7) if torn else "")
  writer = MetricsWriter(tmp_path, resume_step=4)
  for s in range(5, 9):
    writer.write(s, {k: v for k, v in _record(s).items() if k != "step"})
  writer.close()
  text = (tmp_path / "metrics.jsonl").read_text()
  assert text.endswith("\n")
  assert [json.loads(line)["step"] for line in text.splitlines()] == list(range(1, 9))


def test_a_run_restarted_from_scratch_drops_every_old_record(tmp_path):
  _write(tmp_path, [1, 2], _torn(3))  # killed before its first checkpoint
  MetricsWriter(tmp_path, resume_step=0).close()
  assert (tmp_path / "metrics.jsonl").read_text() == ""
