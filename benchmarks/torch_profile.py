"""Where the PyTorch peer's step spends its time: torch.profiler over its training step, summed
per aten op and per category; prints JSON. The counterpart of `benchmarks.step_profile`.

  /work/torchenv/bin/python benchmarks/torch_profile.py [--versus F.json --shape cpu]
      [--peer ../shared/peers/torch_htt_step.py] [--steps 5] [--warmup 3] [-- PEER FLAGS]

Run it with an interpreter that has torch (the project's own environment does not); it imports
nothing of this project. The peer's model flags come from `--versus` (a `benchmarks.versus` JSON,
whose `shapes[SHAPE].torch_flags` match this project's model) or follow `--`. The step is the
peer's own (`htt_losses`, backward, clipping, AdamW) on its own random batch. Every op's self
time is summed into the categories `benchmarks.step_profile` uses: matmul (mm, addmm, bmm and
their backward kernels), attention (scaled_dot_product_attention and its backward),
gather/scatter, sort, reduce, layout (copies, cat, contiguous, transposes that copy),
elementwise, optimizer (inside AdamW's step) and other.
"""

from __future__ import annotations

import argparse
import collections
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PEER = REPO.parent / "shared" / "peers" / "torch_htt_step.py"

CATEGORIES = {
    "matmul": {"mm", "addmm", "bmm", "baddbmm", "addbmm", "matmul", "linear"},
    "gather/scatter": {"gather", "scatter", "scatter_add_", "index", "index_select", "index_put_",
                       "index_add_", "take"},
    "sort": {"sort", "argsort", "topk"},
    "reduce": {"sum", "mean", "var", "var_mean", "std", "norm", "linalg_vector_norm", "max", "min", "amax"},
    "layout": {"copy_", "clone", "contiguous", "cat", "stack", "_to_copy", "to", "permute", "transpose",
               "view", "reshape", "_reshape_alias", "expand", "t", "select", "slice", "unsqueeze",
               "squeeze", "split", "chunk", "as_strided", "unbind", "empty", "empty_like", "zeros",
               "zeros_like", "ones", "fill_", "zero_", "resize_", "empty_strided", "detach", "alias"},
}


def category(name: str, in_optimizer: bool) -> str:
  """An op's category; autograd's node wrappers (e.g. "MmBackward0") are "other" (overhead)."""
  if in_optimizer:
    return "optimizer"
  if "scaled_dot_product" in name or "flash_attention" in name:
    return "attention"
  if not name.startswith("aten::"):
    return "other"
  op = name[len("aten::"):]
  return next((cat for cat, ops in CATEGORIES.items() if op in ops), "elementwise")


def load_peer(path: Path):
  spec = importlib.util.spec_from_file_location("torch_htt_step", path)
  mod = importlib.util.module_from_spec(spec)
  sys.modules[spec.name] = mod  # its dataclasses look themselves up there
  spec.loader.exec_module(mod)
  return mod


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  peer_flags: list[str] = []
  if "--" in argv:
    k = argv.index("--")
    argv, peer_flags = argv[:k], argv[k + 1:]
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--versus", help="a benchmarks.versus JSON to take the peer's model flags from")
  ap.add_argument("--shape", default="cpu", help="which of that JSON's shapes (cpu, paper)")
  ap.add_argument("--peer", default=str(DEFAULT_PEER), help="the PyTorch peer's script")
  ap.add_argument("--steps", type=int, default=5, help="profiled steps")
  ap.add_argument("--warmup", type=int, default=3, help="unprofiled steps first")
  ap.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)), help="torch intra-op threads")
  ap.add_argument("--top", type=int, default=25, help="ops listed by self time")
  args = ap.parse_args(argv)
  if args.versus:
    facts = json.loads(Path(args.versus).read_text())["shapes"][args.shape]
    peer_flags = list(facts["torch_flags"]) + peer_flags
  try:
    import torch
    from torch.profiler import ProfilerActivity, profile
  except ImportError as e:
    print(f"torch_profile: this interpreter has no torch ({e}); run it with one that has", file=sys.stderr)
    return 2
  peer = load_peer(Path(args.peer))
  a = peer.parse_args(peer_flags + [f"--threads={args.threads}"])
  torch.set_num_threads(args.threads)
  torch.manual_seed(a.seed)
  sensors = peer.build_sensors(a)
  model = peer.HTT(sensors, a)
  b = a.batch // 2
  batch = peer.make_batch(sensors, b, torch.Generator().manual_seed(a.seed + 1))
  opt = peer.make_optimizer(model, a)

  def step():
    opt.zero_grad(set_to_none=True)
    loss = peer.htt_losses(model, batch, a.alpha)[0]
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), a.clip)
    opt.step()
    return loss.item()

  for _ in range(args.warmup):
    step()
  t0 = time.perf_counter()
  with profile(activities=[ProfilerActivity.CPU]) as prof:
    for _ in range(args.steps):
      step()
  wall = (time.perf_counter() - t0) / args.steps

  # Self time per event; an event inside the optimizer's step counts as optimizer. Only events of
  # the main thread and the autograd engine's threads exist on CPU; their self times do not
  # overlap within a thread.
  events = prof.events()
  opt_spans = [(e.time_range.start, e.time_range.end) for e in events
               if e.name.startswith("Optimizer.step#")]
  by_op: dict[str, float] = collections.Counter()
  by_cat: dict[str, float] = collections.Counter()
  for e in events:
    if e.name.startswith(("Optimizer.", "ProfilerStep", "autograd::engine", "[memory]")):
      continue
    inside = any(s <= e.time_range.start < t for s, t in opt_spans)
    us = e.self_cpu_time_total
    by_op[e.name] += us
    by_cat[category(e.name, inside)] += us
  busy = sum(by_cat.values()) / 1e6 / args.steps
  out = {"peer": args.peer, "peer_flags": peer_flags, "torch": torch.__version__, "threads": args.threads,
         "batch": a.batch, "steps": args.steps, "step_s_profiled": round(wall, 4),
         "busy_s_per_step": round(busy, 4),
         "categories": {k: {"s_per_step": round(v / 1e6 / args.steps, 4), "share": round(v / sum(by_cat.values()), 4)}
                        for k, v in sorted(by_cat.items(), key=lambda kv: -kv[1])},
         "top_ops": [{"op": k, "s_per_step": round(v / 1e6 / args.steps, 4),
                      "share": round(v / sum(by_op.values()), 4)}
                     for k, v in sorted(by_op.items(), key=lambda kv: -kv[1])[:args.top]]}
  print(json.dumps(out, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
