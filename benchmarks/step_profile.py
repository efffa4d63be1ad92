"""Where the step's time goes: a `jax.profiler` trace of the trainer's step, summed per XLA op.

Usage:
  python -m benchmarks.step_profile --config experiments/configs/htt_cpu.py --json
  python -m benchmarks.step_profile --config experiments/configs/htt_cpu.py --phase mae --top 30

The step (the trainer's, as `benchmarks.step` builds it) is traced for `--steps` steps. Every
thunk event carries the name of its HLO instruction; the compiled module's text maps each name
to its opcode, its fusion kind and the JAX op_name (which holds the Flax module path and
whether it is forward `jvp` or backward `transpose`). Time is summed by
  category: attention (every op of `blocks.attention`'s two passes: scores, softmax, mix and
    their backward), matmul (the other dots and matmul fusions), gather/scatter, sort, reduce,
    layout (copy/transpose), elementwise (loop fusions), other;
  module: encoders / trunk / decoders / predictors / optimizer / loss+masking;
  direction: forward / backward.
Thunks of different threads can overlap, so "busy_s" (the sum) may exceed the wall time.
"""

from __future__ import annotations

import collections
import glob
import json
import os
import re
import statistics
import tempfile
import time

from absl import app, flags
from ml_collections import config_flags

_INSTR = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (\S+?) ([\w\-]+)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_CALLS = re.compile(r"calls=%([\w.\-]+)")
_COMP = re.compile(r"^(?:ENTRY )?%([\w.\-]+) ")


def parse_hlo(text: str) -> dict[str, dict]:
  """instruction name -> {opcode, shape, op_name, kind, has_dot} for every instruction."""
  comps: dict[str, list[str]] = collections.defaultdict(list)  # computation -> opcodes inside
  instrs, current = {}, None
  for line in text.splitlines():
    m = _COMP.match(line)
    if m and not line.startswith(" "):
      current = m.group(1)
      continue
    m = _INSTR.match(line)
    if not m:
      continue
    name, shape, opcode = m.groups()
    comps[current].append(opcode)
    op_name = _OP_NAME.search(line)
    calls = _CALLS.search(line)
    kind = re.search(r"kind=(k\w+)", line)
    instrs[name] = {"opcode": opcode, "shape": shape, "op_name": op_name.group(1) if op_name else "",
                    "calls": calls.group(1) if calls else None, "kind": kind.group(1) if kind else ""}
  for info in instrs.values():
    inner = comps.get(info.pop("calls") or "", [])
    info["has_dot"] = "dot" in inner or "convolution" in inner
    info["inner"] = sorted(set(inner) - {"parameter", "bitcast", "constant", "broadcast"})
  return instrs


def category(info: dict) -> str:
  from htt_jax.model.blocks import ATTENTION_SCOPE  # here: jax is imported after the allocator

  op, name = info["opcode"], info["op_name"]
  if ATTENTION_SCOPE in name:  # blocks.attention's ops: scores, softmax, mix, backward
    return "attention"
  if op in ("dot", "convolution") or info["has_dot"]:
    return "matmul"
  if op in ("gather", "scatter") or {"gather", "scatter"} & set(info["inner"]):
    return "gather/scatter"
  if op == "sort":
    return "sort"
  if op in ("reduce", "reduce-window") or "reduce" in info["inner"]:
    return "reduce"
  if op in ("copy", "transpose") or (op == "fusion" and set(info["inner"]) <= {"copy", "transpose"}):
    return "layout"
  if op == "fusion":
    return "elementwise"
  return "other"


_MODULES = (("Encoder", "encoders"), ("Trunk", "trunk"), ("Decoder", "decoders"),
            ("Predictor", "predictors"))
# Ops that hold other thunks (their events span their children's, so they are not summed).
CONTAINERS = ("conditional", "while", "call")


def module(op_name: str) -> str:
  """The Flax module an op belongs to; ops outside value_and_grad are the optimizer update."""
  for key, label in _MODULES:
    if re.search(rf"\b{key}\b", op_name):
      return label
  if "jvp(" not in op_name and "transpose(" not in op_name:
    return "optimizer+update"
  return "loss+masking+other"


def primitive(info: dict) -> str:
  """The JAX primitive an op came from (last op_name component), e.g. dot_general, erfc."""
  name = info["op_name"].rsplit("/", 1)[-1]
  return re.sub(r"\(.*", "", name) or info["opcode"]


def direction(op_name: str) -> str:
  return "backward" if "transpose(" in op_name else "forward"


def trace_events(trace_dir: str) -> list[tuple[str, float]]:
  """(hlo_op, seconds) for every XLA thunk event in the trace."""
  import jax

  path = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
  if not path:
    raise FileNotFoundError(f"no .xplane.pb under {trace_dir}")
  out = []
  for plane in jax.profiler.ProfileData.from_file(path[0]).planes:
    for line in plane.lines:
      for e in line.events:
        stats = dict(e.stats)
        if "hlo_op" in stats:
          out.append((str(stats["hlo_op"]), e.duration_ns * 1e-9))
  return out


def profile(cfg, *, phase: str = "align", steps: int = 3, top: int = 25) -> dict:
  import jax
  import numpy as np

  from benchmarks.step import _phase_step, build_step
  from experiments.training import sharding
  from htt_jax.pretraining.synthetic_batch import synthetic_batch

  (model, _, mesh, abstract, init_fn, step_fn), _ = build_step(cfg)
  with jax.set_mesh(mesh):
    batch = sharding.global_batch(mesh, synthetic_batch(model, cfg.batch_size))
    key = jax.random.key(0)
    compiled = step_fn.lower(abstract, batch, key).compile()
    instrs = parse_hlo(compiled.as_text())
    state = init_fn(jax.random.key(cfg.seed))
    step0 = np.int32(_phase_step(cfg, phase))

    def run(state):
      return compiled(state.replace(step=jax.device_put(step0, abstract.step.sharding)), batch, key)

    for _ in range(2):
      state, metrics = run(state)
    jax.block_until_ready(state)
    walls = []
    with tempfile.TemporaryDirectory(prefix="htt-trace-") as tmp:
      with jax.profiler.trace(tmp):
        for _ in range(steps):
          t0 = time.perf_counter()
          state, metrics = run(state)
          jax.block_until_ready((state, metrics))
          walls.append(time.perf_counter() - t0)
      events = trace_events(tmp)
  per_op = collections.defaultdict(float)
  unknown = collections.Counter()
  for name, sec in events:
    info = instrs.get(name)
    if info is None or info["opcode"] in CONTAINERS:
      unknown[name if info is None else info["opcode"]] += sec / steps
      continue
    per_op[name] += sec / steps
  busy = sum(per_op.values())
  groups = {g: collections.defaultdict(float)
            for g in ("category", "module", "direction", "module_direction", "primitive")}
  for name, sec in per_op.items():
    info = instrs[name]
    cat, mod, dirn = category(info), module(info["op_name"]), direction(info["op_name"])
    groups["category"][cat] += sec
    groups["module"][mod] += sec
    groups["direction"][dirn] += sec
    groups["module_direction"][f"{mod}/{dirn}"] += sec
    groups["primitive"][primitive(info)] += sec
  ops = sorted(per_op.items(), key=lambda kv: -kv[1])[:top]
  return {
      "phase": phase, "batch_size": cfg.batch_size, "steps": steps,
      "wall_s_per_step": statistics.median(walls), "busy_s_per_step": busy,
      "thunks_per_step": len(events) / steps,
      **{f"by_{g}": {k: {"s": v, "frac": v / busy} for k, v in sorted(d.items(), key=lambda kv: -kv[1])}
         for g, d in groups.items()},
      "top_ops": [{"op": n, "s": s, "frac": s / busy, "category": category(instrs[n]),
                   "shape": instrs[n]["shape"], "op_name": instrs[n]["op_name"][-120:]} for n, s in ops],
      "not_summed_s": dict(unknown.most_common(10)),
      "load_avg_1min": round(os.getloadavg()[0], 2),
  }


def _lines(r: dict) -> list[str]:
  out = [f"phase {r['phase']} | batch {r['batch_size']} | wall {r['wall_s_per_step'] * 1e3:.0f} ms/step | "
         f"busy {r['busy_s_per_step'] * 1e3:.0f} ms | {r['thunks_per_step']:.0f} thunks/step | "
         f"load {r['load_avg_1min']}"]
  for g in ("category", "module", "direction", "primitive"):
    items = list(r[f"by_{g}"].items())[:12]
    out.append(f"by {g}: " + ", ".join(f"{k} {v['frac'] * 100:.1f}%" for k, v in items))
  for o in r["top_ops"]:
    out.append(f"  {o['s'] * 1e3:7.2f} ms {o['frac'] * 100:5.1f}% {o['category']:16s} {o['shape'][:40]:40s} "
               f"{o['op_name'][-70:]}")
  return out


def _define_flags():
  """Command-line flags (defined only when run as a program, so other benchmarks can import
  this module's functions)."""
  config_flags.DEFINE_config_file("config", "experiments/configs/htt_cpu.py", "run config whose step is traced",
                                  lock_config=True)
  flags.DEFINE_string("phase", "align", "align (alpha > 0) or mae (alpha = 0)")
  flags.DEFINE_integer("steps", 3, "traced steps")
  flags.DEFINE_integer("top", 25, "ops listed individually")
  flags.DEFINE_bool("json", False, "print only the JSON result")
  flags.DEFINE_string("out", "", "also write the JSON here (atomically)")


def main(_):
  from experiments.runtime import allocator
  from experiments.runtime.files import write_json_atomic

  f = flags.FLAGS
  res = profile(f.config, phase=f.phase, steps=f.steps, top=f.top)
  res["config"] = config_flags.get_config_filename(f["config"])
  res["host_allocator"] = allocator.loaded()
  if f.out:
    write_json_atomic(f.out, res)
  print(json.dumps(res, indent=1) if f.json else "\n".join(_lines(res)))


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  _define_flags()
  app.run(main)
