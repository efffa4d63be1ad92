"""This project's jitted step against an independent PyTorch step on the same CPU, side by side, as JSON.

Usage:
  python -m benchmarks.versus --torch_python ~/torchenv/bin/python
  python -m benchmarks.versus --torch_python ~/torchenv/bin/python --shapes cpu --repeats 3 \
      --out benchmarks/results/perf/versus.json
  python -m benchmarks.versus --torch_python ~/torchenv/bin/python --shapes cpu --batch_size 8 --repeats 1  # smoke

The PyTorch step is the shared peer `../shared/peers/torch_htt_step.py` (eager; `--torch_step`
names another copy), run with `--pred-self-attn` and model-size flags derived from this project's
config, so both build the same model on the same shapes. Per shape, the two run alternately
(jax, torch, jax, torch, ... for `--repeats` pairs), each in its own process so that neither warms
the other, pinned to the same `--threads` CPUs (torch with as many intra-op threads), under the same
host allocator (this program's, inherited).

Shapes: "paper" (experiments/configs/htt_paper.py at batch 8) and "cpu" (htt_cpu.py at its own
batch, 64), both in the alignment phase (alpha > 0). The jax side is `benchmarks.step --phases
align` (its median step time; matmul peak measured before and after in the same process).

Printed (and written to `--out`): per shape the medians over repeats of both sides' paired
samples/s, their ratio (jax over torch; also the median of the per-repeat ratios), and each
side's fraction of the float32 matmul peak (`benchmarks.peak`, the largest measured in this run),
both counted with this project's analytic FLOPs of the step (htt_jax.pretraining.flops), so the
two fractions compare the same work; torch's own FLOP convention (3x forward) is shown beside it.
Both sides' parameter counts and forward FLOPs per sample are listed, with a note on every
difference. torch is not a dependency of this project: where `--torch_python` cannot import it,
the program says how to install it and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
DEFAULT_TORCH_STEP = REPO.parent / "shared" / "peers" / "torch_htt_step.py"
# name -> (config file relative to the repository, batch size; None: the config's own).
SHAPES = {"paper": ("experiments/configs/htt_paper.py", 8), "cpu": ("experiments/configs/htt_cpu.py", None)}
# The peer builds exactly these sensors and pairs (its PAIRS / ORDERED).
PEER_SENSORS = {"optical": ("dtact9", "gsmini"), "taxel": ("xela", "tac02")}
PEER_PAIRS = (("xela", "dtact9"), ("tac02", "gsmini"))
EXIT_NO_TORCH = 2

INSTALL_HINT = (
    "Install it outside this project's environment, for example\n"
    "  python3 -m venv ~/torchenv && ~/torchenv/bin/pip install torch\n"
    "(if that pulls the CUDA packages, `--index-url https://download.pytorch.org/whl/cpu` gives the CPU-only\n"
    "wheel), then pass --torch_python ~/torchenv/bin/python; or install the optional extra into this\n"
    "environment: pip install -e '.[versus]'.")


class TorchMissing(RuntimeError):
  """`--torch_python` cannot run or cannot import torch."""


def torch_version(python: str) -> str:
  """torch.__version__ as seen by the interpreter `python`; TorchMissing if it has none."""
  try:
    proc = subprocess.run([python, "-c", "import torch, sys; sys.stdout.write(torch.__version__)"],
                          capture_output=True, text=True, timeout=300)
  except OSError as e:
    raise TorchMissing(f"{python} cannot be run ({e})") from e
  except subprocess.TimeoutExpired as e:
    raise TorchMissing(f"{python} did not import torch within 300 s") from e
  if proc.returncode:
    last = (proc.stderr.strip().splitlines() or ["no message"])[-1]
    raise TorchMissing(f"{python} cannot import torch ({last})")
  return proc.stdout.strip()


def torch_missing_message(reason: str) -> str:
  return f"benchmarks.versus: the PyTorch peer needs torch, and {reason}.\n{INSTALL_HINT}"


# --- the shapes -----------------------------------------------------------------------------
def load_config(shape: str, batch_size: int | None = None):
  """The run config of a shape, its batch size set (`batch_size` overrides the shape's)."""
  import importlib

  path, batch = SHAPES[shape]
  cfg = importlib.import_module(path[:-3].replace("/", ".")).get_config()
  batch = batch_size or batch
  if batch is not None:
    cfg.batch_size = batch
  return cfg


def peer_mask_count(num_tokens: int, ratio: float) -> int:
  """Masked tokens of the peer's `Sensor.n_keep`: floor(N * ratio), at least one of each set."""
  n_mask = int(num_tokens * ratio + 1e-6)
  return min(max(n_mask, 1), num_tokens - 1)


def peer_ratio(counts: list[tuple[int, int]]) -> float:
  """A ratio r for which the peer masks m of n tokens for every (n, m) in `counts` (this project
  rounds ratio * N where the peer floors it, so passing the project's ratio can differ by one)."""
  lo = max(m / n for n, m in counts)
  hi = min((m + 1) / n for n, m in counts)
  r = (lo + hi) / 2
  if lo >= hi or any(peer_mask_count(n, r) != m for n, m in counts):
    raise ValueError(f"no single peer mask ratio gives the masked counts {counts}")
  return round(r, 6)


def torch_flags(model, cfg) -> list[str]:
  """Flags of the peer that build this project's model and batch (`model`: htt_jax HTT)."""
  from htt_jax.model import tokenizers

  names = {s.name for s in model.specs}
  wanted = {s for family in PEER_SENSORS.values() for s in family}
  if names != wanted or set(map(tuple, model.pairs)) != set(PEER_PAIRS):
    raise ValueError(f"the peer builds sensors {sorted(wanted)} in pairs {PEER_PAIRS}; this config has "
                     f"{sorted(names)} in {model.pairs}")
  optical = [model.spec(s) for s in PEER_SENSORS["optical"]]
  taxel = [model.spec(s) for s in PEER_SENSORS["taxel"]]
  if any(s.taxel_tokens != "time" for s in taxel):
    raise ValueError("the peer tokenizes taxel windows along time only; this config has "
                     f"model.taxel_tokens={model.config.taxel_tokens!r}")
  if model.config.encoder_out_norm:
    raise ValueError("the peer's encoders end without a layer norm; this config has model.encoder_out_norm=True")
  for group, keys in ((optical, ("frames_per_window", "patch_time", "patch_size")), (taxel, ("patch_time",))):
    for key in keys:
      if len({getattr(s, key) for s in group}) != 1:
        raise ValueError(f"the peer has one {key} for {[s.name for s in group]}; they differ here")

  def ratio(specs, key):
    return peer_ratio([(model.num_tokens(s.name), tokenizers.num_masked(model.num_tokens(s.name), getattr(s, key)))
                       for s in specs])

  c = model.config
  xela, tac02 = model.spec("xela"), model.spec("tac02")
  flags = {
      "batch": cfg.batch_size, "image": c.image_size, "dim": c.dim, "heads": c.num_heads, "mlp-ratio": c.mlp_ratio,
      "enc-depth-optical": c.optical_encoder_depth, "enc-depth-taxel": c.taxel_encoder_depth,
      "trunk-depth": c.trunk_depth, "dec-depth": c.decoder_depth, "dec-dim": c.dim, "dec-heads": c.num_heads,
      "pred-depth": c.predictor_depth, "optical-frames": optical[0].frames_per_window,
      "tubelet": optical[0].patch_time, "patch": optical[0].patch_size,
      "xela-frames": xela.frames_per_window, "xela-channels": xela.channels,
      "tac02-frames": tac02.frames_per_window, "tac02-channels": tac02.channels,
      "taxel-patch": taxel[0].patch_time,
      "mask-optical": ratio(optical, "mae_mask_ratio"), "mask-taxel": ratio(taxel, "mae_mask_ratio"),
      "tgt-mask-optical": ratio(optical, "target_mask_ratio"), "tgt-mask-taxel": ratio(taxel, "target_mask_ratio"),
      "alpha": cfg.align_weight_max, "lr": cfg.optim.peak_lr, "wd": cfg.optim.weight_decay,
      "clip": cfg.optim.clip_norm}
  if cfg.align_weight_max <= 0:
    raise ValueError("the comparison is of the alignment phase: config.align_weight_max must be > 0")
  return ["--pred-self-attn"] + [f"--{k}={v}" for k, v in flags.items()]


def model_facts(shape: str, batch_size: int | None = None) -> dict:
  """What the jax side builds for a shape: config, batch, parameter counts and FLOPs per sample."""
  import jax

  from experiments.training.model_summary import build_model
  from htt_jax.model import tokenizers
  from htt_jax.model.htt import param_counts
  from htt_jax.pretraining import flops

  cfg = load_config(shape, batch_size)
  model = build_model(cfg)
  params = param_counts(jax.eval_shape(lambda: model.init(jax.random.key(0))))
  step = flops.step_flops(model, cfg.batch_size, with_align=True)
  d, per_pair = model.config.dim, cfg.batch_size // len(model.pairs)
  # The predictors' source and query embeddings (D x D each): in this model, not in the peer's.
  embed_fwd = sum(per_pair * 2 * d * d * (model.num_tokens(src) + model.num_tokens(tgt)
                                          - tokenizers.num_masked(model.num_tokens(tgt),
                                                                  model.spec(tgt).target_mask_ratio))
                  for src, tgt in model.ordered_pairs())
  # The last decoder / predictor block computes only the rows the head reads (blocks.Block's
  # query_start); the peer computes every row there.
  c, r = model.config, model.config.mlp_ratio
  last_block = 0.0
  for s in model.specs:
    n = model.num_tokens(s.name)
    if c.decoder_depth:
      last_block += per_pair * (flops.block_flops(n, d, r) - flops.block_flops(
          n, d, r, queries=tokenizers.num_masked(n, s.mae_mask_ratio)))
  for src, tgt in model.ordered_pairs():
    n, n_s = model.num_tokens(tgt), model.num_tokens(src)
    if c.predictor_depth:
      last_block += per_pair * (flops.block_flops(n, d, r, context=n_s) - flops.block_flops(
          n, d, r, context=n_s, queries=tokenizers.num_masked(n, model.spec(tgt).target_mask_ratio)))
  return {
      "config": SHAPES[shape][0], "batch_size": cfg.batch_size, "torch_flags": torch_flags(model, cfg),
      "params": {k: params[k] for k in ("encoders", "trunk", "decoders", "predictors", "total")},
      "predictor_embed_params": len(model.ordered_pairs()) * 2 * (d * d + d),
      "analytic_flops_per_step": step["total"],
      "forward_flops_per_sample": step["forward"] / cfg.batch_size,
      "predictor_embed_forward_flops_per_sample": embed_fwd / cfg.batch_size,
      "last_block_forward_flops_skipped_per_sample": last_block / cfg.batch_size,
      "masked_tokens": {s.name: {"tokens": model.num_tokens(s.name),
                                 "mae": tokenizers.num_masked(model.num_tokens(s.name), s.mae_mask_ratio),
                                 "target": tokenizers.num_masked(model.num_tokens(s.name), s.target_mask_ratio)}
                        for s in model.specs}}


def match_notes(facts: dict, torch_run: dict) -> list[str]:
  """Where the two models differ in parameters or FLOPs per sample, and why."""
  notes = []
  jp, tp = facts["params"], torch_run.get("params", {})
  diff = {g: jp[g] - tp.get(g, 0) for g in ("encoders", "trunk", "decoders", "predictors")}
  extra = facts["predictor_embed_params"]
  if all(v == 0 for g, v in diff.items() if g != "predictors") and diff["predictors"] == extra:
    notes.append(f"parameters: identical but for {extra:,} in this project's predictors: each P_ij has a source "
                 "and a query embedding (D x D + bias) before its blocks, which the peer's lacks")
  elif any(diff.values()):
    notes.append(f"parameters differ unexpectedly per group (jax - torch): {diff}")
  b = facts["batch_size"]
  torch_fwd = torch_run["flops_per_step"] / 3 / b
  fwd_gap = facts["forward_flops_per_sample"] - torch_fwd
  embed = facts["predictor_embed_forward_flops_per_sample"]
  skipped = facts["last_block_forward_flops_skipped_per_sample"]
  explained = (f"the predictor embeddings' {embed / 1e6:.1f} MFLOP ({embed / torch_fwd:.2%} of the peer's forward) "
               f"added and the {skipped / 1e6:.1f} MFLOP ({skipped / torch_fwd:.2%}) this project's last decoder "
               "and predictor blocks skip (only the rows their heads read are computed; the peer computes all)")
  if abs(fwd_gap - (embed - skipped)) <= 1e-9 * torch_fwd:
    notes.append(f"forward matmul FLOPs per sample: identical but for {explained}")
  else:
    notes.append(f"forward matmul FLOPs per sample differ unexpectedly by {fwd_gap / 1e6:.1f} MFLOP; expected: "
                 f"{explained}")
  notes.append("FLOP conventions: the peer counts 3x its forward matmuls everywhere; this project counts the "
               "forward plus twice the forward of the parts that get gradients (encoder passes under "
               "stop_gradient have no backward, patch projections only a weight gradient). Both fractions of "
               "the peak below use this project's count of the same step, so they compare the same work")
  notes.append("masked-token counts: the peer floors ratio * N, this project rounds it; the peer's mask ratios "
               "are chosen so that both mask the same number of tokens of every sensor (masked_tokens)")
  return notes


# --- the two sides --------------------------------------------------------------------------
def run_jax(shape: str, *, batch: int, cpus, steps: int, warmup: int, timeout_s: float) -> dict:
  """benchmarks.step for the shape at `batch`, alpha > 0 phase, in its own process; its figures."""
  from benchmarks import step

  res = step.run_subprocess(["--config", SHAPES[shape][0], "--phases=align", f"--steps={steps}", f"--warmup={warmup}",
                             f"--config.batch_size={batch}"], cpus=cpus, timeout_s=timeout_s)
  phase = res["phases"]["align"]
  return {"samples_per_s": phase["samples_per_s"], "step_s": phase["step_s_median"],
          "cpu_s_per_step": phase["cpu_s_per_step"], "analytic_flops_per_step": phase["analytic_flops"],
          "loss": phase["loss"], "alpha": phase["alpha"], "compile_s": res["compile_s"],
          "peak_gflops": [p for p in res.get("peak_gflops_before_after", []) if p],
          "host_allocator": res.get("host_allocator"), "xla_flags": res.get("xla_flags", ""),
          "batch_size": res["batch_size"], "load_avg_1min": [res["load_avg_1min_before"], res["load_avg_1min_after"]]}


def run_torch(shape: str, *, python: str, script: str, flags: list[str], cpus, steps: int, warmup: int,
              timeout_s: float) -> dict:
  """The peer for the shape in its own process; its `--json` record."""
  cmd = [python, script, *flags, f"--threads={len(cpus)}", f"--steps={steps}", f"--warmup={warmup}", "--json"]
  proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s,
                        preexec_fn=lambda: os.sched_setaffinity(0, cpus))
  if proc.returncode:
    raise RuntimeError(f"{' '.join(cmd)} failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
  return parse_torch_output(proc.stdout)


def parse_torch_output(stdout: str) -> dict:
  """The peer's JSON record: the last stdout line that is a JSON object."""
  for line in reversed(stdout.strip().splitlines()):
    if line.startswith("{"):
      return json.loads(line)
  raise RuntimeError(f"the PyTorch step printed no JSON record:\n{stdout[-2000:]}")


# --- alternation and summary ----------------------------------------------------------------
def alternate(shapes, repeats: int, runner: Callable[[str, str], dict], log=None) -> list[dict]:
  """Runs runner(impl, shape) for impl = jax, torch, jax, torch, ... `repeats` pairs per shape, in
  that order; returns one record per run ({shape, repeat, impl, wall_s, result})."""
  runs = []
  for shape in shapes:
    for repeat in range(repeats):
      for impl in ("jax", "torch"):
        t0 = time.perf_counter()
        result = runner(impl, shape)
        runs.append({"shape": shape, "repeat": repeat, "impl": impl, "wall_s": time.perf_counter() - t0,
                     "result": result})
        if log:
          log(f"{shape} {repeat + 1}/{repeats} {impl}: {result['samples_per_s']:.2f} samples/s")
  return runs


def _median(values):
  return statistics.median(values) if values else None


def summarise(facts: dict[str, dict], runs: list[dict]) -> dict:
  """Medians per shape and side, ratios, fractions of the run's largest measured matmul peak."""
  peaks = [p for r in runs if r["impl"] == "jax" for p in r["result"].get("peak_gflops", [])]
  peak = max(peaks) if peaks else None
  out = {"peak_gflops": peak, "peak_gflops_measured": peaks, "shapes": {}}
  for shape, f in facts.items():
    by = {impl: [r["result"] for r in runs if r["shape"] == shape and r["impl"] == impl] for impl in ("jax", "torch")}
    if not by["jax"] or not by["torch"]:
      continue
    b, flops_step = f["batch_size"], f["analytic_flops_per_step"]
    jax_sps = [r["samples_per_s"] for r in by["jax"]]
    torch_sps = [r["samples_per_s"] for r in by["torch"]]
    jm, tm = _median(jax_sps), _median(torch_sps)

    def fraction(sps):
      return flops_step * sps / b / 1e9 / peak if peak else None

    torch_own = _median([r["gflops_per_s"] for r in by["torch"]])
    out["shapes"][shape] = {
        **{k: f[k] for k in ("config", "batch_size", "torch_flags", "masked_tokens")},
        "params": {"jax": f["params"], "torch": by["torch"][0].get("params")},
        "flops_per_sample": {
            "jax_analytic_step": flops_step / b, "torch_own_convention_step": by["torch"][0]["flops_per_step"] / b,
            "jax_forward": f["forward_flops_per_sample"], "torch_forward": by["torch"][0]["flops_per_step"] / 3 / b},
        "jax": {"samples_per_s": jax_sps, "samples_per_s_median": jm, "fraction_of_peak": fraction(jm),
                "step_s_median": _median([r["step_s"] for r in by["jax"]]),
                "cpu_s_per_step_median": _median([r["cpu_s_per_step"] for r in by["jax"]]),
                "loss": [r["loss"] for r in by["jax"]]},
        "torch": {"samples_per_s": torch_sps, "samples_per_s_median": tm, "fraction_of_peak": fraction(tm),
                  "fraction_of_peak_torch_flops": torch_own / peak if peak else None,
                  "torch_matmul_2048_gflops": _median([r["matmul_gflops_per_s"] for r in by["torch"]
                                                       if r.get("matmul_gflops_per_s")]),
                  "loss_first": [r.get("loss_first") for r in by["torch"]]},
        "ratio": jm / tm,
        "paired_ratios": [j / t for j, t in zip(jax_sps, torch_sps)],
        "paired_ratio_median": _median([j / t for j, t in zip(jax_sps, torch_sps)]),
        "notes": match_notes(f, by["torch"][0])}
  return out


def summary_lines(summary: dict) -> list[str]:
  lines = [f"matmul peak {summary['peak_gflops'] or float('nan'):.1f} GFLOP/s (largest of this run)"]
  for shape, s in summary["shapes"].items():
    j, t = s["jax"], s["torch"]
    frac = lambda v: f"{v * 100:.1f} %" if v is not None else "n/a"
    lines.append(f"{shape:5s} (batch {s['batch_size']}): jax {j['samples_per_s_median']:.2f} | torch "
                 f"{t['samples_per_s_median']:.2f} samples/s | ratio {s['ratio']:.3f} | of peak: jax "
                 f"{frac(j['fraction_of_peak'])}, torch {frac(t['fraction_of_peak'])}")
  return lines


def parse_args(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--shapes", default="paper,cpu",
                      help=f"comma-separated shapes to compare, of {sorted(SHAPES)}")
  parser.add_argument("--repeats", type=int, default=3, help="alternating (jax, torch) pairs per shape")
  parser.add_argument("--batch_size", type=int, default=None,
                      help="paired samples per step for every shape (default: paper 8, cpu the config's 64; "
                           "smaller for smoke runs)")
  parser.add_argument("--steps", type=int, default=10, help="timed steps per run, both sides (jax needs >= 10)")
  parser.add_argument("--warmup", type=int, default=3, help="untimed steps per run before timing, both sides")
  parser.add_argument("--threads", type=int, default=None,
                      help="CPUs both sides are pinned to (torch intra-op threads); default: every CPU "
                           "this process may use")
  parser.add_argument("--torch_python", default=sys.executable,
                      help="interpreter that has torch (default: this one)")
  parser.add_argument("--torch_step", default=str(DEFAULT_TORCH_STEP), help="the PyTorch peer's script")
  parser.add_argument("--timeout_s", type=float, default=1800.0, help="limit on each run's seconds")
  parser.add_argument("--out", default="", help="also write the JSON here (atomically)")
  args = parser.parse_args(argv)
  args.shapes = [s for s in args.shapes.split(",") if s]
  unknown = sorted(set(args.shapes) - set(SHAPES))
  if unknown or not args.shapes:
    parser.error(f"--shapes: unknown {unknown or 'none given'}; choose from {sorted(SHAPES)}")
  if args.repeats < 1:
    parser.error("--repeats must be >= 1")
  if args.batch_size is not None and (args.batch_size < 2 or args.batch_size % 2):
    parser.error("--batch_size must be an even number >= 2 (half per pair)")
  if args.steps < 10:
    parser.error("--steps must be >= 10 (benchmarks.step takes a median of at least 10 steps)")
  if args.warmup < 0:
    parser.error("--warmup must be >= 0")
  available = sorted(os.sched_getaffinity(0))
  if args.threads is None:
    args.threads = len(available)
  if not 1 <= args.threads <= len(available):
    parser.error(f"--threads must be in 1..{len(available)} (the CPUs this process may use)")
  args.cpus = available[:args.threads]
  return args


def main(argv=None) -> int:
  args = parse_args(argv)
  try:
    version = torch_version(args.torch_python)
  except TorchMissing as e:
    print(torch_missing_message(str(e)), file=sys.stderr)
    return EXIT_NO_TORCH
  if not os.path.isfile(args.torch_step):
    print(f"benchmarks.versus: the PyTorch step {args.torch_step} does not exist (--torch_step)", file=sys.stderr)
    return EXIT_NO_TORCH

  from experiments.runtime import allocator, files

  facts = {shape: model_facts(shape, args.batch_size) for shape in args.shapes}

  def runner(impl, shape):
    if impl == "jax":
      return run_jax(shape, batch=facts[shape]["batch_size"], cpus=args.cpus, steps=args.steps, warmup=args.warmup,
                     timeout_s=args.timeout_s)
    return run_torch(shape, python=args.torch_python, script=args.torch_step, flags=facts[shape]["torch_flags"],
                     cpus=args.cpus, steps=args.steps, warmup=args.warmup, timeout_s=args.timeout_s)

  load_before = round(os.getloadavg()[0], 2)
  runs = alternate(args.shapes, args.repeats, runner, log=lambda s: print(s, file=sys.stderr, flush=True))
  res = {"command": sys.orig_argv, "torch_python": args.torch_python, "torch": version,
         "torch_step": args.torch_step, "threads": args.threads, "cpus": args.cpus,
         "host_allocator": allocator.loaded(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
         "repeats": args.repeats, "steps": args.steps, "warmup": args.warmup,
         "load_avg_1min_before": load_before, "load_avg_1min_after": round(os.getloadavg()[0], 2)}
  res.update(summarise(facts, runs))
  if load_before > 0.5:  # (afterwards the load is this program's own)
    # torch's OpenMP threads wait for one another at every parallel region; with another process on a
    # core its steps slow down many times over (here 18 s instead of 0.55 s), XLA's far less.
    res["warning"] = (f"the machine was not quiet (1-minute load {load_before} at the start): these figures "
                      "compare nothing")
  res["runs"] = runs
  if args.out:
    files.write_json_atomic(args.out, res)
  print("\n".join(summary_lines(res) + [res.get("warning", "")]).strip(), file=sys.stderr)
  print(json.dumps(res, indent=1))
  return 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it; both sides inherit it (experiments/runtime/allocator.py)
  sys.exit(main())
