"""Soak: minutes of CPU-default pretraining; memory, disk and throughput must stay flat.

Usage:
  python -m benchmarks.soak --minutes 30
  python -m benchmarks.soak --minutes 3 --checkpoint_every 10 --workdir /tmp/soak

Starts `experiments.pretrain` with `experiments/configs/htt_cpu.py` in a subprocess (total_steps
large so it never ends by itself, `keep_checkpoints` 3, a checkpoint every `--checkpoint_every`
steps: the default 20 saves about once a minute at the ~0.35 steps/s this shared 2-core machine
gives the CPU default) and samples every `--sample_s` seconds:
  - resident memory (VmRSS) of the training process and its children, from /proc;
  - disk use of the workdir, split into checkpoints/ and the rest (metrics, TensorBoard,
    figures: logs that grow by design);
  - the step reached (metrics.jsonl), hence throughput (steps/s);
  - CPU seconds the training process used (utime + stime), hence CPU seconds per step: the cost
    of a step whatever share of the cores the run gets, so a decay of the program itself shows
    even when the wall-clock rate follows the other jobs on a shared machine;
  - the host's load average.
After `--minutes` it sends SIGTERM (the trainer saves a checkpoint and exits; the time that takes
is reported too), prints JSON and writes benchmarks/results/soak.json and soak.png.

Steady state starts once `keep_checkpoints` checkpoints exist, all written after the config's
`align_hold_steps` (before that the checkpoint folder is filling up by design, and steps with
alpha = 0 skip the alignment branch: cheaper steps, and the frozen predictors' zero optimizer
moments compress well, so early checkpoints are smaller). Start / middle / end: medians of the
first, middle and last tenth of the steady samples for memory and disk, rates over the first,
middle and last third; RSS and disk growth are least-squares slopes over the steady samples.

Data: the cached simulated `small` set (~/.cache/htt_jax/hpt-sim-small-seed0); the soak waits
for its manifest.json (the main job generates it) and never generates it itself.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
DEFAULT_DATA = Path("~/.cache/htt_jax/hpt-sim-small-seed0").expanduser()


def _process_tree_files(pid: int, name: str):
  """Yields the text of /proc/<p>/<name> for `pid` and each live descendant (depth first)."""
  todo = [pid]
  while todo:
    p = todo.pop()
    try:
      with open(f"/proc/{p}/{name}") as f:
        yield f.read()
      for task in os.listdir(f"/proc/{p}/task"):
        with open(f"/proc/{p}/task/{task}/children") as f:
          todo += [int(c) for c in f.read().split()]
    except (FileNotFoundError, ProcessLookupError):
      continue


def rss_bytes(pid: int) -> int:
  """Resident memory of `pid` and all its descendants (bytes; 0 once it has exited)."""
  return sum(int(line.split()[1]) * 1024 for text in _process_tree_files(pid, "status")
             for line in text.splitlines() if line.startswith("VmRSS:"))


def cpu_seconds(pid: int) -> float:
  """User + system CPU time of `pid` and its live descendants (s), from /proc/<pid>/stat."""
  tick = os.sysconf("SC_CLK_TCK")
  total = 0.0
  for text in _process_tree_files(pid, "stat"):
    fields = text.rsplit(")", 1)[1].split()
    total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
  return total


def disk_bytes(path: Path) -> int:
  """Bytes of the regular files under `path` (files deleted while walking are skipped)."""
  total = 0
  try:
    entries = list(os.scandir(path))
  except (FileNotFoundError, NotADirectoryError):
    return 0
  for e in entries:
    try:
      if e.is_dir(follow_symlinks=False):
        total += disk_bytes(Path(e.path))
      elif e.is_file(follow_symlinks=False):
        total += e.stat(follow_symlinks=False).st_size
    except FileNotFoundError:
      continue
  return total


def last_step(metrics: Path) -> int:
  """The step of metrics.jsonl's last complete line (0 before the first)."""
  try:
    with open(metrics, "rb") as f:
      f.seek(0, os.SEEK_END)
      f.seek(max(0, f.tell() - 8192))
      lines = f.read().split(b"\n")
  except FileNotFoundError:
    return 0
  for line in reversed(lines[:-1]):  # the last element is after the final newline
    try:
      return int(json.loads(line)["step"])
    except (ValueError, KeyError):
      continue
  return 0


def checkpoint_steps(workdir: Path) -> tuple[list[int], int]:
  """(complete step folders, temporary folders of saves in progress)."""
  try:
    names = os.listdir(workdir / "checkpoints")
  except FileNotFoundError:
    return [], 0
  return sorted(int(n) for n in names if n.isdigit()), sum("tmp" in n for n in names)


def sample(proc, workdir: Path, t0: float) -> dict:
  steps, tmp = checkpoint_steps(workdir)
  ckpt = disk_bytes(workdir / "checkpoints")
  return {"t_s": round(time.time() - t0, 1), "step": last_step(workdir / "metrics.jsonl"),
          "rss_mb": round(rss_bytes(proc.pid) / 2**20, 1), "cpu_s": round(cpu_seconds(proc.pid), 1),
          "checkpoints_mb": round(ckpt / 2**20, 2),
          "other_mb": round((disk_bytes(workdir) - ckpt) / 2**20, 2),
          "checkpoints": steps, "tmp_dirs": tmp, "load1": round(os.getloadavg()[0], 2)}


def _median(xs):
  xs = sorted(xs)
  return xs[len(xs) // 2] if xs else None


def _slope_per_hour(ts, ys) -> float:
  n = len(ts)
  if n < 2:
    return 0.0
  mt, my = sum(ts) / n, sum(ys) / n
  var = sum((t - mt) ** 2 for t in ts)
  return 0.0 if var == 0 else 3600 * sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / var


def summarize(samples: list[dict], keep: int, after_step: int = 0) -> dict:
  """Start / middle / end figures of the steady state and the flatness verdicts.

  Steady: `keep` checkpoints exist and all were written after step `after_step` (the CPU
  default holds the alignment weight at 0 for its first steps, which skips the alignment branch:
  those steps are cheaper and their optimizer moments of the frozen predictors compress better).
  """
  steady = [s for s in samples if len(s["checkpoints"]) >= keep and min(s["checkpoints"]) > after_step]
  if len(steady) < 10:
    return {"steady_samples": len(steady), "note": "too short: fewer than 10 steady samples"}
  n = len(steady)
  tenth = max(1, n // 10)
  parts = {"start": steady[:tenth], "middle": steady[n // 2 - tenth // 2:n // 2 - tenth // 2 + tenth],
           "end": steady[-tenth:]}
  # Throughput over thirds of the steady window (steps are logged every log_every steps, so
  # short windows would alias).
  thirds = [steady[i * n // 3:(i + 1) * n // 3 + 1] for i in range(3)]
  rate = [(p[-1]["step"] - p[0]["step"]) / max(p[-1]["t_s"] - p[0]["t_s"], 1e-9) for p in thirds]
  # CPU seconds per step: what the run costs, whatever share of the shared cores it gets.
  cost = [(p[-1]["cpu_s"] - p[0]["cpu_s"]) / max(p[-1]["step"] - p[0]["step"], 1) for p in thirds]
  out = {"steady_samples": n, "steady_from_s": steady[0]["t_s"], "steady_to_s": steady[-1]["t_s"]}
  for name, part in parts.items():
    out[name] = {"t_s": part[0]["t_s"], "rss_mb": _median([s["rss_mb"] for s in part]),
                 "checkpoints_mb": _median([s["checkpoints_mb"] for s in part]),
                 "other_mb": _median([s["other_mb"] for s in part]),
                 "load1": _median([s["load1"] for s in part])}
  for name, r, c, p in zip(("start", "middle", "end"), rate, cost, thirds):
    out[name]["steps_per_s"] = round(r, 4)
    out[name]["cpu_s_per_step"] = round(c, 3)
    # The peak per third: a leak raises it; the kernel reclaiming pages only makes dips.
    out[name]["rss_peak_mb_of_third"] = max(s["rss_mb"] for s in p)
  ts = [s["t_s"] for s in steady]
  ckpt = [s["checkpoints_mb"] for s in steady]
  out["rss_growth_mb_per_h"] = round(_slope_per_hour(ts, [s["rss_mb"] for s in steady]), 1)
  out["rss_min_max_mb"] = [min(s["rss_mb"] for s in steady), max(s["rss_mb"] for s in steady)]
  out["checkpoints_min_max_mb"] = [min(ckpt), max(ckpt)]
  out["checkpoints_growth_mb_per_h"] = round(_slope_per_hour(ts, ckpt), 2)
  out["max_checkpoint_folders"] = max(len(s["checkpoints"]) for s in steady)
  out["other_growth_mb_per_h"] = round(_slope_per_hour(ts, [s["other_mb"] for s in steady]), 2)
  out["throughput_end_over_start"] = round(rate[2] / rate[0], 3) if rate[0] else None
  out["cpu_s_per_step_end_over_start"] = round(cost[2] / cost[0], 3) if cost[0] else None
  loads = [s["load1"] for s in steady]
  out["load1_min_median_max"] = [min(loads), _median(loads), max(loads)]
  return out


def plot(samples: list[dict], summary: dict, path: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  t = [s["t_s"] / 60 for s in samples]
  fig, ax = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
  ax[0].plot(t, [s["rss_mb"] for s in samples])
  ax[0].set_ylabel("RSS of training (MB)")
  ax[0].set_ylim(bottom=0)
  ax[1].plot(t, [s["checkpoints_mb"] for s in samples], label="checkpoints/")
  ax[1].plot(t, [s["other_mb"] for s in samples], label="metrics, TensorBoard, figures")
  ax[1].set_ylabel("workdir disk (MB)")
  ax[1].legend(loc="upper left")
  rates = [0.0] + [(b["step"] - a["step"]) / max(b["t_s"] - a["t_s"], 1e-9)
                   for a, b in zip(samples, samples[1:])]
  # Steps are logged in blocks: a rolling mean over ~2 minutes shows the trend.
  k = max(1, int(120 / max(samples[1]["t_s"] - samples[0]["t_s"], 1))) if len(samples) > 1 else 1
  smooth = [sum(rates[max(0, i - k + 1):i + 1]) / len(rates[max(0, i - k + 1):i + 1])
            for i in range(len(rates))]
  ax[2].plot(t, smooth, label="steps/s (2-min mean)")
  ax2 = ax[2].twinx()
  ax2.plot(t, [s["load1"] for s in samples], color="grey", alpha=0.5, label="load average (1 min)")
  ax2.set_ylabel("load average")
  ax[2].set_ylabel("steps/s")
  # Between consecutive samples at which the logged step moved (steps are logged in blocks).
  moved = [s for a, s in zip(samples, samples[1:]) if s["step"] > a["step"]]
  ax[3].plot([b["t_s"] / 60 for b in moved[1:]],
             [(b["cpu_s"] - a["cpu_s"]) / (b["step"] - a["step"]) for a, b in zip(moved, moved[1:])],
             ".", ms=3, label="CPU s per step (training process)")
  ax[3].set_ylabel("CPU s / step")
  ax[3].set_ylim(bottom=0)
  ax[3].legend(loc="upper left")
  ax[3].set_xlabel("minutes")
  ax[2].legend(loc="upper left")
  ax2.legend(loc="upper right")
  if "steady_from_s" in summary:
    for a in ax:
      a.axvline(summary["steady_from_s"] / 60, color="k", ls=":", lw=0.8)
  fig.suptitle("soak: CPU-default pretraining (dotted: steady state starts)")
  fig.tight_layout()
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
  fig.savefig(tmp, dpi=90)
  plt.close(fig)
  os.replace(tmp, path)


def _write_json(path: Path, obj) -> None:
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
  tmp.write_text(json.dumps(obj, indent=1))
  os.replace(tmp, path)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--minutes", type=float, default=30.0, help="training time before SIGTERM, in minutes")
  ap.add_argument("--checkpoint_every", type=int, default=20, help="steps between checkpoints")
  ap.add_argument("--keep", type=int, default=3, help="checkpoints kept (config.keep_checkpoints)")
  ap.add_argument("--log_every", type=int, default=10, help="steps between metrics lines (config.log_every)")
  ap.add_argument("--sample_s", type=float, default=10.0, help="seconds between samples")
  ap.add_argument("--data_root", default=str(DEFAULT_DATA), help="HPT store to train on (never generated here)")
  ap.add_argument("--workdir", default="", help="default: a temporary folder, removed afterwards")
  ap.add_argument("--name", default="soak", help="results file stem under benchmarks/results/")
  ap.add_argument("--wait_data_s", type=float, default=3600.0,
                  help="seconds to wait for the store's manifest.json before giving up")
  args = ap.parse_args(argv)

  sys.path.insert(0, str(REPO))
  from experiments.configs import htt_cpu
  after_step = htt_cpu.get_config().align_hold_steps
  data = Path(args.data_root).expanduser()
  waited = time.time()
  while not (data / "manifest.json").is_file():
    if time.time() - waited > args.wait_data_s:
      print(f"soak: {data / 'manifest.json'} did not appear in {args.wait_data_s:.0f} s", file=sys.stderr)
      return 2
    time.sleep(10)

  tmpdir = None
  if args.workdir:
    workdir = Path(args.workdir).resolve()
  else:
    tmpdir = tempfile.TemporaryDirectory(prefix="htt-soak-")
    workdir = Path(tmpdir.name) / "workdir"
  cmd = [sys.executable, "-m", "experiments.pretrain", "--config", str(REPO / "experiments/configs/htt_cpu.py"),
         "--workdir", str(workdir), f"--config.data.root={data}", "--config.total_steps=10000000",
         f"--config.checkpoint_every={args.checkpoint_every}", f"--config.keep_checkpoints={args.keep}",
         f"--config.log_every={args.log_every}"]
  workdir.mkdir(parents=True, exist_ok=True)
  log = open(workdir.parent / f"{workdir.name}.soak.log", "w")
  env = dict(os.environ, PYTHONPATH=str(REPO))
  t0 = time.time()
  proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
  samples = []
  try:
    while time.time() - t0 < args.minutes * 60:
      if proc.poll() is not None:
        raise RuntimeError(f"training exited early with status {proc.returncode}; see {log.name}")
      samples.append(sample(proc, workdir, t0))
      print(json.dumps(samples[-1]), flush=True)
      time.sleep(args.sample_s)
    t_term = time.time()
    proc.send_signal(signal.SIGTERM)  # the trainer saves after this step and exits
    code = proc.wait(timeout=600)
    stop_s = time.time() - t_term
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.wait()
    log.close()
  final_steps, final_tmp = checkpoint_steps(workdir)
  result = {
      "benchmark": "soak", "command": " ".join(["python -m benchmarks.soak"] + (argv or sys.argv[1:])),
      "config": "experiments/configs/htt_cpu.py", "data": str(data), "minutes": args.minutes,
      "checkpoint_every": args.checkpoint_every, "keep_checkpoints": args.keep,
      "log_every": args.log_every, "sample_s": args.sample_s, "cpus": os.cpu_count(),
      "steady_after_step": after_step,
      "summary": summarize(samples, args.keep, after_step),
      "sigterm": {"exit_code": code, "seconds_to_exit": round(stop_s, 1),
                  "last_logged_step": last_step(workdir / "metrics.jsonl"),
                  "checkpoints_after_exit": final_steps, "tmp_dirs_after_exit": final_tmp},
      "samples": samples,
  }
  steps = [s["checkpoints"] for s in samples]
  saves = sorted({c for cs in steps for c in cs})
  times = {c: next(s["t_s"] for s in samples if c in s["checkpoints"]) for c in saves}
  gaps = [times[b] - times[a] for a, b in zip(saves, saves[1:])]
  result["save_interval_s_median"] = _median(gaps)
  RESULTS.mkdir(parents=True, exist_ok=True)
  _write_json(RESULTS / f"{args.name}.json", result)
  plot(samples, result["summary"], RESULTS / f"{args.name}.png")
  print(json.dumps({k: v for k, v in result.items() if k != "samples"}, indent=1))
  if tmpdir is not None:
    tmpdir.cleanup()
  return 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  sys.exit(main())
