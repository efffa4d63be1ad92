"""What a policy run leaves behind: result.json, result.md (success rate mean ± std over seeds,
failure modes counted, timings) and per condition a frame strip PNG of one successful and one
failed rollout (tactile frames minus the reference, and the qpos / force traces)."""

from __future__ import annotations

import io

import numpy as np

OUTCOME_ORDER = ("success", "slip", "crush", "drop", "jam", "timeout")
LABELS = {"qpos": "qpos", "wrench": "qpos + wrench", "htt": "qpos + HTT", "random": "qpos + random-init HTT"}


def outcome_names(counts: dict) -> list[str]:
  """The failure modes in a fixed order, unknown ones after (sorted)."""
  known = [o for o in OUTCOME_ORDER if o in counts]
  return known + sorted(o for o in counts if o not in OUTCOME_ORDER)


def count(outcomes) -> dict[str, int]:
  """Outcome -> episodes, in `outcome_names` order."""
  counts: dict[str, int] = {}
  for o in outcomes:
    counts[o] = counts.get(o, 0) + 1
  return {k: counts[k] for k in outcome_names(counts)}


def summarize(per_seed: list[dict]) -> dict:
  """Success rate (%) mean ± std (population std, as the probes) over seeds, outcomes summed."""
  rates = np.asarray([r["success_rate"] for r in per_seed], np.float64)
  counts: dict[str, int] = {}
  for r in per_seed:
    for k, v in r["outcomes"].items():
      counts[k] = counts.get(k, 0) + int(v)
  return {"success_rate": {"mean": float(rates.mean()), "std": float(rates.std()), "values": rates.tolist()},
          "outcomes": {k: counts[k] for k in outcome_names(counts)},
          "episodes": int(sum(counts.values()))}


def claim(result: dict) -> dict:
  """The paper's Q4 claim on this table: "HTT embeddings beat the raw wrench, which beats qpos
  only", and the control: HTT beats the same architecture at random weights. A comparison holds
  when the mean success rate is higher; it is robust when the gap exceeds both stds."""
  rates = {c: r["summary"]["success_rate"] for c, r in result["results"].items()}

  def beats(a, b):
    if a not in rates or b not in rates:
      return None
    gap = rates[a]["mean"] - rates[b]["mean"]
    return {"better": a, "worse": b, "gap": gap, "holds": gap > 0,
            "robust": gap > max(rates[a]["std"], rates[b]["std"])}

  order = [beats("htt", "wrench"), beats("wrench", "qpos")]
  ran = all(o is not None for o in order)
  return {"claim": "HTT embeddings beat the raw wrench, which beats qpos only",
          "holds": ran and all(o["holds"] for o in order), "ran": ran,
          "comparisons": [o for o in order if o is not None],
          "control": beats("htt", "random")}


def claim_text(c: dict) -> str:
  if not c["ran"]:
    return f"Paper's claim ({c['claim']}): not checked (needs the qpos, wrench and htt conditions)."
  parts = [f"{LABELS[o['better']]} {'>' if o['holds'] else '<='} {LABELS[o['worse']]} by {o['gap']:+.1f} points"
           f"{' (beyond the seeds std)' if o['robust'] else ''}" for o in c["comparisons"]]
  text = f"Paper's claim ({c['claim']}): **{'holds' if c['holds'] else 'does not hold'}** here: {'; '.join(parts)}."
  if c["control"] is not None:
    o = c["control"]
    text += (f" Control: {LABELS['htt']} {'beats' if o['holds'] else 'does not beat'} the same architecture at "
             f"random weights ({o['gap']:+.1f} points).")
  return text


def markdown(result: dict) -> str:
  conds = result["conditions"]
  modes = outcome_names({k: 0 for c in conds for k in result["results"][c]["summary"]["outcomes"]})
  failures = [m for m in modes if m != "success"]
  d = result["demos"]
  lines = [f"# Policies from tactile embeddings: task `{result['task']}`", "",
           f"fingertips: {', '.join(result['fingertips'])}; backbone: `{result['backbone']}`  ",
           f"demonstrations: {d['used']} successful of {d['recorded']} recorded by the scripted expert "
           f"(seed {d['seed']}, {d['frames']} frames)  ",
           f"policy: ACT without CVAE, chunk K = {result['policy']['chunk']}, temporal ensembling m = "
           f"{result['ensemble_m']}, tactile {result['embedding']}; {result['train']['steps']} BC steps  ",
           f"rollouts: {result['rollouts']} per seed (env seeds {result['rollout_seeds'][0]}.."
           f"{result['rollout_seeds'][1] - 1}, the same for every seed and condition); seeds {result['seeds']}",
           "", "| observations | success (%) mean ± std | per seed | " + " | ".join(failures) +
           " | train s / seed | rollouts s / seed |",
           "|---|---|---|" + "---|" * len(failures) + "---|---|"]
  for c in conds:
    r = result["results"][c]
    s = r["summary"]
    per = ", ".join(f"{v:.0f}" for v in s["success_rate"]["values"])
    counts = " | ".join(str(s["outcomes"].get(m, 0)) for m in failures)
    train_s = np.mean([p["train_seconds"] for p in r["per_seed"]])
    roll_s = np.mean([p["rollout_seconds"] for p in r["per_seed"]])
    lines.append(f"| {LABELS.get(c, c)} | {s['success_rate']['mean']:.1f} ± {s['success_rate']['std']:.1f} | "
                 f"{per} | {counts} | {train_s:.0f} | {roll_s:.0f} |")
  lines += ["", claim_text(claim(result))]
  lines += ["", "Failure modes are episodes summed over seeds. Strips: one success and one failure per "
            "condition (seed 0)."]
  for c in conds:
    if result["results"][c].get("strip"):
      lines.append(f"\n![{c}]({result['results'][c]['strip']})")
  return "\n".join(lines) + "\n"



def _tactile_images(thumbs):
  """Images for a fingertip's thumbnails on one shared scale: optical frame-minus-reference as RGB
  around grey, taxel |(x, y, z)| per taxel on its square grid when the channels allow, else one
  row. Returns (images, cmap, vmax)."""
  thumbs = np.asarray(thumbs, np.float32)
  if thumbs.ndim == 4:
    scale = max(float(np.abs(thumbs).max()), 1e-6)
    return list(np.clip(0.5 + thumbs / (2 * scale), 0, 1)), None, None
  c = thumbs.shape[-1]
  side = int(round(np.sqrt(c / 3))) if c % 3 == 0 else 0
  if side and side * side * 3 == c:
    images = np.linalg.norm(thumbs.reshape(len(thumbs), side, side, 3), axis=-1)
    return list(images), "magma", max(float(images.max()), 1e-6)
  return [t[None] for t in thumbs], "coolwarm", max(float(np.abs(thumbs).max()), 1e-6)


def strip_png(episodes, picks: dict, fingertips, title: str, qpos_names=None, frames: int = 6) -> bytes:
  """PNG: per picked episode (label -> index into `episodes`, or None), one row of tactile frames
  per fingertip at `frames` times up to its end (each fingertip on one colour scale over the
  episode: the last frame of each window minus the reference), and a trace row (each qpos joint
  scaled to its range over the episode, |force| per fingertip in newtons)."""
  from matplotlib.figure import Figure  # object API: no pyplot state, no display

  nf = len(fingertips)
  rows = len(picks) * (nf + 1)
  fig = Figure(figsize=(2.0 * frames, 1.9 * rows))
  grid = fig.add_gridspec(rows, frames)
  trace = episodes.trace
  for p, (label, index) in enumerate(picks.items()):
    top = p * (nf + 1)
    if index is None:
      ax = fig.add_subplot(grid[top:top + nf + 1, :])
      ax.axis("off")
      ax.text(0.5, 0.5, f"no {label} episode in these rollouts", ha="center", va="center")
      continue
    length = int(episodes.length[index])
    times = np.unique(np.linspace(0, length - 1, frames).round().astype(int))
    for f, sensor in enumerate(fingertips):
      images, cmap, vmax = _tactile_images(trace[f"thumb{f}"][index][times])
      for col, (t, image) in enumerate(zip(times, images)):
        ax = fig.add_subplot(grid[top + f, col])
        vmin = -vmax if cmap == "coolwarm" else 0
        ax.imshow(image, cmap=cmap, vmin=None if vmax is None else vmin, vmax=vmax,
                  aspect="auto" if image.shape[0] == 1 else None)
        ax.set_xticks([])
        ax.set_yticks([])
        if col == 0:
          ax.set_ylabel(sensor, fontsize=8)
        if f == 0:
          ax.set_title(f"step {t}", fontsize=8)
    ax = fig.add_subplot(grid[top + nf, :])
    steps = np.arange(length)
    qpos = trace["qpos"][index, :length]
    names = list(qpos_names or [f"qpos[{q}]" for q in range(qpos.shape[1])])
    for q in range(qpos.shape[1]):  # each joint on its own range (their units differ: mm, rad)
      lo, hi = float(qpos[:, q].min()), float(qpos[:, q].max())
      ax.plot(steps, (qpos[:, q] - lo) / max(hi - lo, 1e-9), lw=0.9, label=f"{names[q]} [{lo:.3g}, {hi:.3g}]")
    ax.set_ylabel("qpos (min-max)", fontsize=8)
    ax2 = ax.twinx()
    force = np.linalg.norm(trace["wrench"][index, :length, :, :3], axis=-1)
    for f, sensor in enumerate(fingertips):
      ax2.plot(steps, force[:, f], lw=1.4, ls="--", color=f"C{qpos.shape[1] + f}", label=f"|F| {sensor}")
    ax2.set_ylabel("|force| (N)", fontsize=8)
    ax.set_xlabel("control step", fontsize=8)
    ax.set_title(f"{label}: env seed {int(episodes.seeds[index])}, outcome {episodes.outcome[index]} "
                 f"after {length} steps", fontsize=9)
    handles = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    ax.legend(handles, [h.get_label() for h in handles], fontsize=6, loc="upper left", ncol=4)
  fig.suptitle(title, fontsize=10)
  fig.tight_layout(rect=(0, 0, 1, 0.97))
  buf = io.BytesIO()
  fig.savefig(buf, format="png", dpi=90)
  return buf.getvalue()


def pick_episodes(outcomes) -> dict:
  """{"success": first successful index or None, "failure": first failed index or None}."""
  outcomes = np.asarray(outcomes)
  ok = np.flatnonzero(outcomes == "success")
  bad = np.flatnonzero(outcomes != "success")
  return {"success": int(ok[0]) if len(ok) else None, "failure": int(bad[0]) if len(bad) else None}


def q4_markdown(results: dict) -> str:
  """The paper's Q4 table over tasks: success (%) mean ± std over seeds per observation condition
  (rows) and task (columns), the failure modes, and the claim checked per task. `results`: task ->
  the result of `run.run_policy`."""
  tasks = list(results)
  conds = list(dict.fromkeys(c for r in results.values() for c in r["conditions"]))
  first = next(iter(results.values()))
  lines = ["## Q4 analogue: closed-loop policies from tactile embeddings (success %, mean ± std over seeds)", "",
           f"ACT-style behaviour cloning (no CVAE, chunk K = {first['policy']['chunk']}, temporal ensembling m = "
           f"{first['ensemble_m']}) on {first['demos']['used']} scripted-expert demonstrations per task; "
           f"{len(first['seeds'])} seeds x {first['rollouts']} rollouts; fingertips {', '.join(first['fingertips'])}; "
           f"tactile embeddings: {first['embedding']} tokens of the frozen backbone `{first['backbone']}`.", "",
           "| observations | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
  for c in conds:
    cells = []
    for t in tasks:
      r = results[t]["results"].get(c)
      if r is None:
        cells.append("-")
        continue
      s = r["summary"]
      fails = ", ".join(f"{k} {v}" for k, v in s["outcomes"].items() if k != "success")
      rate = f"{s['success_rate']['mean']:.1f} ± {s['success_rate']['std']:.1f}"
      cells.append(f"{rate} ({fails})" if fails else rate)
    lines.append(f"| {LABELS.get(c, c)} | " + " | ".join(cells) + " |")
  lines += ["", "Failure modes in brackets: episodes summed over seeds."]
  lines += [f"- `{t}`: {claim_text(claim(results[t]))}" for t in tasks]
  return "\n".join(lines) + "\n"
