"""Each claim of the paper's §5 and appendix, checked on the reproduced results.

A claim holds when the means compare as the paper says; it is marked `robust` when every margin
it rests on is larger than the standard deviations (over seeds) of both sides. Claims about
baselines that are not reproduced here (T3, SITR) and about robot policies are left out.
"""

from __future__ import annotations

import dataclasses

from experiments.evaluation.reproduce.tables import LOWER_IS_BETTER, SENSOR_NAMES, overall, stat

OPTICAL = ("dtact9", "gsmini")


@dataclasses.dataclass
class Comparison:
  """a beats b on one cell."""

  what: str
  a: tuple | None
  b: tuple | None
  metric: str

  @property
  def ran(self) -> bool:
    return self.a is not None and self.b is not None

  @property
  def margin(self) -> float:
    d = self.a[0] - self.b[0]
    return -d if self.metric in LOWER_IS_BETTER else d

  @property
  def wins(self) -> bool:
    return self.margin > 0

  @property
  def robust(self) -> bool:
    return abs(self.margin) > max(self.a[1], self.b[1])

  def text(self) -> str:
    if not self.ran:
      return f"{self.what}: not run"
    digits = 3 if self.metric in LOWER_IS_BETTER else 2
    return f"{self.what}: {self.a[0]:.{digits}f} vs {self.b[0]:.{digits}f} ({self.margin:+.{digits}f})"


def _beats(results, mode, a, b, sensor, task, metric) -> Comparison:
  return Comparison(f"{SENSOR_NAMES.get(sensor, sensor)} {a} vs {b}",
                    stat(results, mode, a, sensor, task, metric),
                    stat(results, mode, b, sensor, task, metric), metric)


def _claim(cid, source, paper, check, comps, rule="all", need=None) -> dict:
  """rule "all": every comparison must be won; "count": at least `need` of them."""
  ran = [c for c in comps if c.ran]
  if not ran or len(ran) < len(comps):
    holds, robust = None, None
  elif rule == "all":
    holds = all(c.wins for c in ran)
    robust = holds and all(c.robust for c in ran)
  else:
    won = [c for c in ran if c.wins]
    holds = len(won) >= need
    robust = holds and sum(c.robust for c in won) >= need
  return {"id": cid, "source": source, "paper": paper, "check": check, "holds": holds,
          "robust": robust, "evidence": "; ".join(c.text() for c in comps)}


def check_all(results, sensors, meta) -> list[dict]:
  R = results
  ft = "finetune"
  claims = []
  acc = ("classification", "accuracy")
  force = ("force", "mae_3d")
  slip = ("slip", "macro_f1")
  claims.append(_claim(
      "T1.1", "Table 1, §5.2", "Both MAE and HTT outperform Scratch on every sensor (classification).",
      "finetuned top-1, MAE > Scratch and HTT > Scratch on each sensor",
      [_beats(R, ft, m, "Scratch", s, *acc) for s in sensors for m in ("MAE", "HTT")]))
  claims.append(_claim(
      "T1.2", "§5.2", "Alignment improves accuracy on the optical sensors (+4.8 % on 9DTact, +2.8 % "
      "on GSMini).", "finetuned top-1, HTT > MAE on dtact9 and gsmini",
      [_beats(R, ft, "HTT", "MAE", s, *acc) for s in OPTICAL if s in sensors]))
  claims.append(_claim(
      "T1.3", "§5.2", "...but alignment underperforms on Xela (-4.3 %).",
      "finetuned top-1, MAE > HTT on xela", [_beats(R, ft, "MAE", "HTT", "xela", *acc)]))
  claims.append(_claim(
      "T1.4", "Table 1", "HTT has the best overall classification accuracy (66.20 vs MAE 65.38, "
      "Scratch 47.54).", "finetuned top-1 averaged over the four sensors",
      [Comparison(f"Overall HTT vs {b}", overall(R, ft, "HTT", sensors, *acc),
                  overall(R, ft, b, sensors, *acc), "accuracy") for b in ("MAE", "Scratch")]))
  for cid, (task, metric), name in (("T2.1", force, "force (3-D MAE)"), ("T2.2", slip, "slip (macro-F1)")):
    claims.append(_claim(
        cid, "Table 2, §5.3", f"Both pretrained variants substantially outperform the baselines on "
        f"every sensor for {name}.", f"finetuned {metric}, MAE and HTT better than Scratch on each sensor",
        [_beats(R, ft, m, "Scratch", s, task, metric) for s in sensors for m in ("MAE", "HTT")]))
  for cid, (task, metric), name in (("T2.3", force, "force"), ("T2.4", slip, "slip detection")):
    claims.append(_claim(
        cid, "§5.3", f"HTT outperforms MAE on three of four sensors in {name}.",
        f"finetuned {metric}, HTT better than MAE on >= 3 sensors",
        [_beats(R, ft, "HTT", "MAE", s, task, metric) for s in sensors], rule="count",
        need=max(len(sensors) - 1, 1)))
  claims.append(_claim(
      "T2.5", "Table 2", "HTT is best overall on both force (0.636 N) and slip (56.35 %).",
      "finetuned Overall 3-D MAE and macro-F1, HTT better than MAE and Scratch",
      [Comparison(f"Overall {t} HTT vs {b}", overall(R, ft, "HTT", sensors, t, k),
                  overall(R, ft, b, sensors, t, k), k)
       for t, k in (force, slip) for b in ("MAE", "Scratch")]))
  claims.append(_claim(
      "A1.1", "Appendix, Table A1", "Normal force is consistently the harder axis across all sensors "
      "and methods.", "finetuned normal (z) MAE > shear (mean of x, y) MAE for every sensor and method",
      [Comparison(f"{SENSOR_NAMES.get(s, s)} {m} shear vs normal MAE",
                  stat(R, ft, m, s, "force", "mae_shear"), stat(R, ft, m, s, "force", "mae_normal"),
                  "mae_3d") for s in sensors for m in ("Scratch", "MAE", "HTT")]))
  claims.append(_scratch_collapse(R, sensors))
  claims.append(_htt_all_classes(R, sensors))
  claims.append(_claim(
      "L.1", "issue acceptance 2 (not in the paper)", "A pretrained backbone's linear probe beats the "
      "same architecture with random weights on every sensor's classification.",
      "linear-probe top-1, MAE and HTT > random weights (re-drawn per seed) on each sensor",
      [_beats(R, "linear", m, "Scratch", s, *acc) for s in sensors for m in ("MAE", "HTT")]))
  unseen = (meta.get("unseen") or {}).get("sensor")
  if unseen:
    claims.append(_claim(
        "Q5.1", "§5.4 (Sharpa, ManiFeel TacRGB)", "An existing sensor's encoder serves an unseen "
        "sensor zero-shot.", f"finetuned top-1 on {unseen} classification: HTT zero-shot "
        f"({meta['unseen']['zero_shot_from']} encoder) > Scratch",
        [_beats(R, ft, "HTT zero-shot", "Scratch", unseen, *acc)]))
    claims.append(_claim(
        "Q5.2", "§5.4 (ManiFeel TacFF), issue acceptance 4", "A new encoder trained with the MAE "
        "loss against the frozen pretrained trunk adapts HTT to a new sensor.",
        f"finetuned top-1 on {unseen} classification: HTT adapted > Scratch",
        [_beats(R, ft, "HTT adapted", "Scratch", unseen, *acc)]))
  return claims


def _support(R, sensor):
  for (mode, method, s, task), r in R.items():
    if s == sensor and task == "slip" and r["per_seed"] and "support" in r["per_seed"][0]:
      return r["per_seed"][0]["support"]
  return None


def _scratch_collapse(R, sensors) -> dict:
  paper = ("The from-scratch baseline collapses to the dominant slide class on most sensors "
           "(near-zero F1 on the rare static and incipient classes).")
  rows, collapsed, ran = [], 0, 0
  for s in sensors:
    st = stat(R, "finetune", "Scratch", s, "slip", "f1_static")
    inc = stat(R, "finetune", "Scratch", s, "slip", "f1_incipient")
    if st is None or inc is None:
      rows.append(f"{SENSOR_NAMES.get(s, s)}: not run")
      continue
    ran += 1
    c = st[0] < 5.0 and inc[0] < 5.0
    collapsed += c
    rows.append(f"{SENSOR_NAMES.get(s, s)}: F1 static {st[0]:.1f}, incipient {inc[0]:.1f}"
                f"{' (collapsed)' if c else ''}")
  holds = None if ran < len(sensors) else collapsed > len(sensors) / 2
  return {"id": "A2.1", "source": "Appendix, Table A2", "paper": paper,
          "check": "finetuned Scratch with F1 static < 5 % and F1 incipient < 5 % on more than half "
                   "of the sensors", "holds": holds, "robust": None, "evidence": "; ".join(rows)}


def _htt_all_classes(R, sensors) -> dict:
  paper = "HTT instead produces non-trivial F1 across all three classes."
  rows, ok, testable, ran = [], True, True, 0
  for s in sensors:
    f1 = [stat(R, "finetune", "HTT", s, "slip", k) for k in ("f1_static", "f1_incipient", "f1_slide")]
    if any(v is None for v in f1):
      rows.append(f"{SENSOR_NAMES.get(s, s)}: not run")
      continue
    ran += 1
    sup = _support(R, s) or [1, 1, 1]
    for name, v, n in zip(("static", "incipient", "slide"), f1, sup):
      if n == 0:
        testable = False
        rows.append(f"{SENSOR_NAMES.get(s, s)} {name}: no test windows")
      else:
        ok &= v[0] > 0.0
    rows.append(f"{SENSOR_NAMES.get(s, s)}: " + "/".join(f"{v[0]:.1f}" for v in f1))
  holds = None if ran < len(sensors) else ok
  return {"id": "A2.2", "source": "Appendix, Table A2", "paper": paper,
          "check": "finetuned HTT F1 > 0 on static, incipient and slide on every sensor (classes "
                   "with test windows)" + ("" if testable else "; some classes have no test windows"),
          "holds": holds, "robust": None, "evidence": "; ".join(rows)}


def markdown(claims: list[dict]) -> str:
  mark = {True: "holds", False: "does not hold", None: "not run"}
  lines = ["# The paper's claims on this data", "",
           "`robust`: every margin exceeds both sides' standard deviation over seeds; `within seed "
           "noise`: the means compare as the paper says, but some margin does not.", "",
           "| id | claim (paper) | how it is checked here | result | evidence |", "|---|---|---|---|---|"]
  for c in claims:
    res = mark[c["holds"]]
    if c["holds"] and c.get("robust") is not None:
      res += " (robust)" if c["robust"] else " (within seed noise)"
    lines.append(f"| {c['id']} | {c['paper']} *({c['source']})* | {c['check']} | **{res}** | "
                 f"{c['evidence']} |")
  return "\n".join(lines) + "\n"
