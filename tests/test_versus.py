"""benchmarks.versus without torch: flags, the peer's shapes, the "torch missing" exit, the summary."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import versus
from htt_jax.model import tokenizers

REPO = Path(__file__).resolve().parents[1]


def _fake_python(tmp_path, body: str) -> str:
  path = tmp_path / "python"
  path.write_text(f"#!/bin/sh\n{body}\n")
  path.chmod(0o755)
  return str(path)


def test_a_python_without_torch_is_reported_with_how_to_install_it(tmp_path):
  fake = _fake_python(tmp_path, 'echo "ModuleNotFoundError: No module named \'torch\'" >&2; exit 1')
  with pytest.raises(versus.TorchMissing, match="cannot import torch.*No module named 'torch'"):
    versus.torch_version(fake)
  with pytest.raises(versus.TorchMissing, match="cannot be run"):
    versus.torch_version(str(tmp_path / "missing-python"))
  env = dict(os.environ, HTT_ALLOCATOR="system", JAX_PLATFORMS="cpu")
  proc = subprocess.run([sys.executable, "-m", "benchmarks.versus", "--torch_python", fake, "--shapes", "cpu"],
                        cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
  assert proc.returncode == versus.EXIT_NO_TORCH, proc.stderr
  assert "needs torch" in proc.stderr and "pip install torch" in proc.stderr and "--torch_python" in proc.stderr
  assert proc.stdout == ""


def test_the_project_interpreter_without_torch_is_refused():
  try:
    import torch  # noqa: F401
  except ImportError:
    with pytest.raises(versus.TorchMissing):
      versus.torch_version(sys.executable)
  else:
    pytest.skip("torch is importable here")


@pytest.mark.parametrize("argv, message", [
    (["--shapes", "paper,huge"], "unknown"), (["--repeats", "0"], "--repeats"), (["--steps", "3"], "--steps"),
    (["--threads", "100000"], "--threads"), (["--warmup", "-1"], "--warmup"), (["--batch_size", "3"], "--batch_size")])
def test_bad_arguments_are_refused(argv, message, capsys):
  with pytest.raises(SystemExit):
    versus.parse_args(argv)
  assert message in capsys.readouterr().err


def test_default_arguments():
  args = versus.parse_args([])
  assert args.shapes == ["paper", "cpu"] and args.repeats == 3 and args.torch_python == sys.executable
  assert args.threads == len(os.sched_getaffinity(0)) == len(args.cpus) and args.batch_size is None
  assert versus.model_facts("paper", 4)["batch_size"] == 4


def test_peer_ratio_reproduces_this_projects_masked_counts():
  for n, ratio in ((392, 0.9), (32, 0.9), (392, 0.75), (32, 0.75)):
    m = tokenizers.num_masked(n, ratio)
    assert versus.peer_mask_count(n, versus.peer_ratio([(n, m)])) == m
  # Rounding vs flooring differs without the correction: 0.9 * 392 = 352.8.
  assert tokenizers.num_masked(392, 0.9) == 353 and versus.peer_mask_count(392, 0.9) == 352
  # One ratio for two taxel sensors of different lengths (xela 5 tokens, tac02 10).
  r = versus.peer_ratio([(5, 3), (10, 6)])
  assert versus.peer_mask_count(5, r) == 3 and versus.peer_mask_count(10, r) == 6
  with pytest.raises(ValueError):
    versus.peer_ratio([(5, 1), (10, 6)])


@pytest.mark.parametrize("shape", ["paper", "cpu"])
def test_torch_flags_build_the_same_model_and_exist_in_the_peer(shape):
  facts = versus.model_facts(shape)
  flags = dict(f.lstrip("-").split("=", 1) if "=" in f else (f.lstrip("-"), True) for f in facts["torch_flags"])
  cfg = versus.load_config(shape)
  assert flags["pred-self-attn"] is True and flags["tac02-channels"] == "75"
  assert int(flags["batch"]) == facts["batch_size"] == (8 if shape == "paper" else cfg.batch_size)
  assert int(flags["image"]) == cfg.model.image_size and int(flags["trunk-depth"]) == cfg.model.trunk_depth
  assert float(flags["alpha"]) > 0
  for s, counts in facts["masked_tokens"].items():
    family = "optical" if s in versus.PEER_SENSORS["optical"] else "taxel"
    n = counts["tokens"]
    assert versus.peer_mask_count(n, float(flags[f"mask-{family}"])) == counts["mae"]
    assert versus.peer_mask_count(n, float(flags[f"tgt-mask-{family}"])) == counts["target"]
  if versus.DEFAULT_TORCH_STEP.exists():  # every flag is one the peer defines
    defined = set(re.findall(r'add_argument\("--([\w-]+)"', versus.DEFAULT_TORCH_STEP.read_text()))
    assert set(flags) <= defined, set(flags) - defined
  # Parameters of this model: the peer's (BUILD_NOTES: paper 22,887,852) plus the predictor embeddings.
  if shape == "paper":
    assert facts["params"]["total"] == 22_887_852
    assert facts["params"]["predictors"] - facts["predictor_embed_params"] == 7_276_800


def _jax_result(sps, peak):
  return {"samples_per_s": sps, "step_s": 8 / sps, "cpu_s_per_step": 16 / sps, "loss": 1.0, "peak_gflops": [peak]}


def _torch_result(sps, facts):
  b = facts["batch_size"]
  torch_fwd = (facts["forward_flops_per_sample"] - facts["predictor_embed_forward_flops_per_sample"]
               + facts["last_block_forward_flops_skipped_per_sample"])
  flops_step = 3 * torch_fwd * b
  params = dict(facts["params"])
  params["predictors"] -= facts["predictor_embed_params"]
  return {"samples_per_s": sps, "flops_per_step": flops_step, "gflops_per_s": flops_step * sps / b / 1e9,
          "params": params, "matmul_gflops_per_s": 150.0, "loss_first": 1.0}


def test_runs_alternate_and_the_summary_takes_medians_and_ratios(tmp_path):
  facts = {"paper": versus.model_facts("paper")}
  jax_sps, torch_sps = iter([4.0, 3.0, 5.0]), iter([2.0, 2.5, 4.0])
  calls = []

  def runner(impl, shape):
    calls.append((impl, shape))
    return _jax_result(next(jax_sps), 180.0 + len(calls)) if impl == "jax" else _torch_result(
        next(torch_sps), facts[shape])

  runs = versus.alternate(["paper"], 3, runner)
  assert calls == [("jax", "paper"), ("torch", "paper")] * 3
  out = versus.summarise(facts, runs)
  s = out["shapes"]["paper"]
  assert out["peak_gflops"] == 185.0  # the largest peak measured in the run
  assert s["jax"]["samples_per_s_median"] == 4.0 and s["torch"]["samples_per_s_median"] == 2.5
  assert s["ratio"] == pytest.approx(4.0 / 2.5)
  assert s["paired_ratios"] == pytest.approx([2.0, 1.2, 1.25]) and s["paired_ratio_median"] == pytest.approx(1.25)
  per_sample = facts["paper"]["analytic_flops_per_step"] / 8
  assert s["jax"]["fraction_of_peak"] == pytest.approx(per_sample * 4.0 / 1e9 / 185.0)
  assert s["torch"]["fraction_of_peak"] == pytest.approx(per_sample * 2.5 / 1e9 / 185.0)
  f = facts["paper"]
  assert s["flops_per_sample"]["jax_forward"] - s["flops_per_sample"]["torch_forward"] == pytest.approx(
      f["predictor_embed_forward_flops_per_sample"] - f["last_block_forward_flops_skipped_per_sample"])
  notes = " ".join(s["notes"])
  assert "identical but for" in notes and "unexpected" not in notes and "FLOP conventions" in notes
  torch_run = _torch_result(1.0, f)
  torch_run["flops_per_step"] *= 1.01
  assert any("differ unexpectedly" in n for n in versus.match_notes(f, torch_run))
  path = tmp_path / "versus.json"
  from experiments.runtime import files
  files.write_json_atomic(path, {**out, "runs": runs})
  assert json.loads(path.read_text())["shapes"]["paper"]["ratio"] == pytest.approx(1.6)
  assert versus.summary_lines(out)[1].startswith("paper (batch 8): jax 4.00 | torch 2.50 samples/s | ratio 1.600")


def test_a_parameter_mismatch_is_noted():
  facts = versus.model_facts("cpu")
  torch_run = _torch_result(1.0, facts)
  torch_run["params"]["trunk"] += 1
  assert any("unexpectedly" in n for n in versus.match_notes(facts, torch_run))


def test_parse_torch_output_takes_the_last_json_line():
  out = 'torch 2.x | x86_64\nthroughput: 3 paired samples/s\n{"samples_per_s": 3.0}\n'
  assert versus.parse_torch_output(out) == {"samples_per_s": 3.0}
  with pytest.raises(RuntimeError, match="no JSON"):
    versus.parse_torch_output("no record\n")


def test_torch_profile_sorts_ops_into_step_profiles_categories():
  from benchmarks import torch_profile as tp
  cases = {"aten::mm": "matmul", "aten::addmm": "matmul",
           "aten::_scaled_dot_product_flash_attention_for_cpu_backward": "attention",
           "aten::copy_": "layout", "aten::gather": "gather/scatter", "aten::sort": "sort",
           "aten::sum": "reduce", "aten::gelu_backward": "elementwise", "MmBackward0": "other"}
  for op, cat in cases.items():
    assert tp.category(op, in_optimizer=False) == cat, op
  assert tp.category("aten::mm", in_optimizer=True) == "optimizer"


def test_torch_profile_without_torch_says_so(capsys):
  import importlib.util
  if importlib.util.find_spec("torch") is not None:
    pytest.skip("this interpreter has torch")
  from benchmarks import torch_profile as tp
  assert tp.main(["--", "--batch=2"]) == 2
  assert "no torch" in capsys.readouterr().err


def test_a_config_with_taxel_tokens_is_refused_the_peer_has_none():
  from experiments.training.model_summary import build_model
  cfg = versus.load_config("cpu")
  cfg.model.taxel_tokens = "taxel"
  with pytest.raises(ValueError, match="taxel_tokens='taxel'"):
    versus.torch_flags(build_model(cfg), cfg)


def test_a_config_with_encoder_out_norm_is_refused_the_peer_has_none():
  from experiments.training.model_summary import build_model
  cfg = versus.load_config("cpu")
  cfg.model.encoder_out_norm = True
  with pytest.raises(ValueError, match="encoder_out_norm=True"):
    versus.torch_flags(build_model(cfg), cfg)
