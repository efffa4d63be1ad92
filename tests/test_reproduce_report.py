"""A tiny reproduction end to end (one sensor, one task): report.md renders and every link resolves."""

import re

import pytest

from experiments.evaluation.reproduce import run as reproduce


@pytest.mark.slow  # two tiny pretrainings and six probes: ~2 min
def test_tiny_reproduction_writes_a_report_whose_links_exist(tiny_dataset, tmp_path):
  out = tmp_path / "repro"
  reproduce.reproduce(tiny_dataset, out, "tiny", sensors=("xela",), tasks=("classification",), unseen=False,
                      log=lambda s: None)
  report = (out / "report.md").read_text()
  assert "## The paper's claims on this data" in report and "| Method |" in report
  links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
  assert any("loss_curves.png" in link for link in links) and any("confusion.png" in link for link in links)
  missing = [link for link in links if not (out / link).is_file()]
  assert not missing, missing
