"""The reproduce tables and claim checks on hand-made results, and the pretraining it plans."""

import jax
import numpy as np
import pytest

from experiments.evaluation.reproduce import claims as reproduce_claims
from experiments.evaluation.reproduce import tables as reproduce_tables
from tests import pretrain_runner as pr

SENSORS = ("xela", "tac02", "dtact9", "gsmini")


def _result(**metrics):
  """A probe result with the given per-seed values per metric."""
  n = len(next(iter(metrics.values())))
  per_seed = [{"seed": i, **{k: v[i] for k, v in metrics.items()}} for i in range(n)]
  per_seed[0]["support"] = [10, 2, 40]
  summary = {k: {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)), "values": list(v)}
             for k, v in metrics.items()}
  return {"per_seed": per_seed, "summary": summary}


def make_results(htt_xela_acc=(50.0, 52.0)):
  """MAE and HTT beat Scratch everywhere; HTT > MAE on optical sensors; MAE > HTT on xela."""
  r = {}
  acc = {"Scratch": (30.0, 32.0), "MAE": (60.0, 61.0), "HTT": (64.0, 66.0)}
  for s in SENSORS:
    for m, a in acc.items():
      if s == "xela" and m == "HTT":
        a = htt_xela_acc
      r[("finetune", m, s, "classification")] = _result(accuracy=a)
      r[("linear", m, s, "classification")] = _result(accuracy=tuple(x - 10 for x in a))
      force = {"Scratch": 1.2, "MAE": 0.8, "HTT": 0.7}[m]
      r[("finetune", m, s, "force")] = _result(
          mae_3d=(force, force + 0.01), mae_shear=(force / 2, force / 2), mae_normal=(2 * force, 2 * force))
      f1 = {"Scratch": (0.0, 0.0, 90.0), "MAE": (40.0, 5.0, 90.0), "HTT": (45.0, 10.0, 92.0)}[m]
      r[("finetune", m, s, "slip")] = _result(
          macro_f1=(sum(f1) / 3, sum(f1) / 3 + 1), f1_static=(f1[0], f1[0]),
          f1_incipient=(f1[1], f1[1]), f1_slide=(f1[2], f1[2]))
  return r


def _by_id(claims):
  return {c["id"]: c for c in claims}


def test_claims_hold_on_results_that_satisfy_them():
  meta = {"unseen": None}
  claims = _by_id(reproduce_claims.check_all(make_results(), SENSORS, meta))
  for cid in ("T1.1", "T1.2", "T1.3", "T1.4", "T2.1", "T2.2", "T2.3", "T2.4", "T2.5", "A1.1", "A2.1",
              "A2.2", "L.1"):
    assert claims[cid]["holds"] is True, (cid, claims[cid]["evidence"])
  assert claims["T1.2"]["robust"] is True  # HTT 65 vs MAE 60.5, stds ~1.4 and 0.7
  assert "Q5.1" not in claims
  md = reproduce_claims.markdown(list(claims.values()))
  assert "| T1.2 |" in md and "**holds (robust)**" in md.split("| T1.2 |")[1].split("\n")[0]


def test_claims_that_hold_inside_the_seed_spread_say_so():
  # HTT beats MAE on Xela and TAC-02 force by 0.001 N while their seeds spread by 0.007, so
  # only 2 of the 3 wins T2.3 needs are robust: it holds, not robustly.
  results = make_results()
  for s in ("xela", "tac02"):
    results[("finetune", "HTT", s, "force")] = _result(
        mae_3d=(0.799, 0.809), mae_shear=(0.4, 0.4), mae_normal=(1.6, 1.6))
  claims = _by_id(reproduce_claims.check_all(results, SENSORS, {"unseen": None}))
  assert claims["T2.3"]["holds"] is True and claims["T2.3"]["robust"] is False
  row = reproduce_claims.markdown([claims["T2.3"]]).split("| T2.3 |")[1].split("\n")[0]
  assert "**holds (within seed noise)**" in row


def test_claims_fail_or_are_not_run_when_the_results_say_so():
  # HTT on xela worse than Scratch: T1.1 fails, T1.3 (MAE > HTT on xela) still holds.
  results = make_results(htt_xela_acc=(20.0, 21.0))
  claims = _by_id(reproduce_claims.check_all(results, SENSORS, {"unseen": None}))
  assert claims["T1.1"]["holds"] is False
  assert "Xela HTT vs Scratch: 20.50 vs 31.00 (-10.50)" in claims["T1.1"]["evidence"]
  assert claims["T1.3"]["holds"] is True
  del results[("finetune", "HTT", "gsmini", "slip")]
  claims = _by_id(reproduce_claims.check_all(results, SENSORS, {"unseen": None}))
  assert claims["T2.2"]["holds"] is None and claims["A2.2"]["holds"] is None
  md = reproduce_claims.markdown(list(claims.values()))
  assert "| T1.1 |" in md and "does not hold" in md and "not run" in md


def test_tables_mark_best_and_average_overall_per_seed():
  results = make_results()
  table = reproduce_tables.method_by_sensor_table(results, "finetune", ["Scratch", "MAE", "HTT"],
                                                  SENSORS, "classification", "accuracy")
  rows = {line.split("|")[1].strip(): line for line in table.splitlines()[2:]}
  # Overall per seed for HTT: seed 0 (50 + 64 * 3) / 4 = 60.5, seed 1 (52 + 66 * 3) / 4 = 62.5.
  assert "**61.50 ± 1.41**" in rows["HTT"]
  assert "<u>60.50 ± 0.71</u>" in rows["MAE"]  # second best overall is underlined
  assert rows["Scratch"].count("**") == 0
  force = reproduce_tables.full_table(results, "finetune", ["Scratch", "MAE", "HTT"], SENSORS, "force",
                                      reproduce_tables.FORCE_ROWS)
  assert "| Xela | 3D | 1.205 ± 0.007 | <u>0.805 ± 0.007</u> | **0.705 ± 0.007** |" in force
  assert reproduce_tables.overall(results, "finetune", "HTT", SENSORS, "slip", "nonexistent") is None
  # Ties share the mark; a column of equal values is not marked at all.
  marks = reproduce_tables._rank_marks([(1.0, 0.0), (2.0, 0.0), (2.0, 0.1)], "accuracy")
  assert marks == ["<u>1.00 ± 0.00</u>", "**2.00 ± 0.00**", "**2.00 ± 0.10**"]
  assert reproduce_tables._rank_marks([(1.0, 0.0), (1.0, 0.0)], "mae_3d") == ["1.000 ± 0.000"] * 2
  assert reproduce_tables.stat(results, "finetune", "HTT", "gelsight", "slip", "macro_f1") is None


def test_comparison_direction_for_errors():
  c = reproduce_claims.Comparison("x", (0.5, 0.01), (0.7, 0.02), "mae_3d")
  assert c.wins and c.robust and c.margin == pytest.approx(0.2)
  c = reproduce_claims.Comparison("x", (60.0, 5.0), (58.0, 1.0), "accuracy")
  assert c.wins and not c.robust


def test_a_saved_probe_result_is_recognised_after_its_json_round_trip():
  """Resuming must reuse a probe made with the same config (tuples come back from JSON as
  lists) and redo one made with another config or other seeds."""
  import dataclasses
  import json

  from experiments.evaluation.reproduce.run import SCALES, made_with
  cfg = SCALES["cpu"].linear
  assert cfg.weight_decay_grid  # a tuple field, the case that broke resuming
  saved = json.loads(json.dumps({"config": dataclasses.asdict(cfg), "seeds": [0, 1, 2]}))
  assert made_with(saved, cfg, [0, 1, 2])
  assert not made_with(saved, cfg, [0, 1])
  assert not made_with(saved, dataclasses.replace(cfg, steps=cfg.steps + 1), [0, 1, 2])


def test_cpu_scale_pretrains_the_main_job_as_htt_and_mae_on_its_alpha_zero_steps(tmp_path):
  """HTT is the README main job's config as it is (htt_cpu.py), MAE the same at alpha = 0; they
  differ in the alignment keys alone, so the alpha = 0 hold is a prefix they share."""
  from experiments import configs
  from experiments.evaluation.reproduce.run import SCALES, pretrain_configs, shared_prefix_steps
  from htt_jax.pretraining import schedules
  scale = SCALES["cpu"]
  cfgs = pretrain_configs(scale, tmp_path)
  main_job = configs.load_file(scale.pretrain_config)
  main_job.data.root = str(tmp_path.resolve())
  assert cfgs["HTT"].to_dict() == main_job.to_dict()
  mae, htt = (c.to_dict() for c in cfgs.values())
  assert {k for k in mae if mae[k] != htt[k]} == {"align_weight_max"} and mae["align_weight_max"] == 0.0
  prefix = shared_prefix_steps(cfgs)
  assert scale.shared_prefix and 0 < prefix == htt["align_hold_steps"] < htt["total_steps"]
  alpha = [float(schedules.align_weight(t, weight_max=htt["align_weight_max"], hold_steps=htt["align_hold_steps"],
                                        ramp_steps=htt["align_ramp_steps"])) for t in range(htt["total_steps"])]
  assert max(alpha[:prefix]) == 0 and alpha[-1] == pytest.approx(htt["align_weight_max"])


def test_no_shared_prefix_when_the_configs_differ_beyond_alignment(tmp_path):
  from experiments.evaluation.reproduce.run import SCALES, pretrain_configs, shared_prefix_steps
  cfgs = pretrain_configs(SCALES["cpu"], tmp_path)
  cfgs["MAE"].optim.peak_lr *= 2
  assert shared_prefix_steps(cfgs) == 0
  cfgs = pretrain_configs(SCALES["cpu"], tmp_path)
  cfgs["MAE"].align_weight_max = 0.1  # MAE must be alpha = 0 throughout
  assert shared_prefix_steps(cfgs) == 0


@pytest.mark.slow  # four tiny pretrainings: ~1.5 min
def test_backbones_from_a_shared_prefix_equal_their_separate_runs(tiny_dataset, tmp_path):
  """MAE and HTT continued from their shared alpha = 0 steps end where each run alone from
  scratch ends: HTT bit for bit (the same program, resumed exactly), MAE to float rounding (its
  last steps compile without the alignment branch)."""
  from experiments.evaluation.reproduce.run import Clock, Scale, pretrain, pretrain_configs
  from experiments.training import trainer
  from htt_jax.backbone import load_backbone
  scale = Scale(name="t", pretrain_config="experiments/configs/htt_tiny.py", shared_prefix=True,
                pretrain_overrides=(("total_steps", 6), ("checkpoint_every", 6), ("log_every", 3),
                                    ("figure_every", 0), ("align_hold_steps", 3), ("align_ramp_steps", 2)))
  paths = pretrain(scale, tiny_dataset, tmp_path / "shared", lambda s: None, Clock())
  for name in ("MAE", "HTT"):  # each branch ran only the steps after the prefix
    assert sorted(pr.losses(paths[name].parent)) == [4, 5, 6], name
  assert sorted(pr.losses(tmp_path / "shared" / "pretrain" / "prefix")) == [1, 2, 3]
  for name, cfg in pretrain_configs(scale, tiny_dataset).items():
    trainer.train(cfg, tmp_path / "alone" / name)
  params = {(how, name): load_backbone(path).params for name in ("MAE", "HTT")
            for how, path in (("shared", paths[name]), ("alone", tmp_path / "alone" / name / "backbone"))}
  leaves = {k: jax.tree.leaves(v) for k, v in params.items()}
  for a, b in zip(leaves["shared", "HTT"], leaves["alone", "HTT"]):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(leaves["shared", "MAE"], leaves["alone", "MAE"]):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
  assert max(float(np.abs(a - b).max()) for a, b in zip(leaves["shared", "MAE"], leaves["shared", "HTT"])) > 1e-4


def test_task_steps_give_one_task_its_own_finetuning_budget():
  """The cpu scale finetunes classification for longer than force and slip, on both families,
  with the warm-up at the same fraction; linear probes and the other tasks are unchanged."""
  import dataclasses

  from experiments.evaluation.reproduce.run import SCALES
  scale = SCALES["cpu"]
  (task, taxel_steps, optical_steps), = scale.task_steps
  for optical, base, steps in ((False, scale.finetune, taxel_steps),
                               (True, scale.finetune_optical, optical_steps)):
    cfg = scale.probe_config("finetune", optical, task)
    assert cfg.steps == steps > base.steps
    assert cfg.warmup_steps / cfg.steps == pytest.approx(base.warmup_steps / base.steps)
    assert dataclasses.replace(cfg, steps=base.steps, warmup_steps=base.warmup_steps) == base
    assert scale.probe_config("finetune", optical, "slip") == base
  assert scale.probe_config("linear", True, task) == scale.linear


def test_task_lr_gives_one_task_its_own_learning_rate():
  """The cpu scale finetunes force at lr 1e-3 on both families (E29), and nothing else about
  force, classification or slip changes with it; `experiments.probe --protocol cpu` runs it."""
  import dataclasses

  from experiments.evaluation.probe.run import protocol_config
  from experiments.evaluation.reproduce.run import SCALES
  scale = SCALES["cpu"]
  assert scale.task_lr == (("force", 1e-3, 1e-3),)
  for optical, base in ((False, scale.finetune), (True, scale.finetune_optical)):
    force = scale.probe_config("finetune", optical, "force")
    assert force.lr == 1e-3 != base.lr
    assert dataclasses.replace(force, lr=base.lr) == base
    assert protocol_config("cpu", "finetune", "force", optical) == force
    assert protocol_config("cpu", "finetune", "force", optical, lr=3e-4).lr == 3e-4
    assert scale.probe_config("finetune", optical, "slip") == base
    assert scale.probe_config("finetune", optical, "classification").lr == base.lr
  assert scale.probe_config("linear", False, "force") == scale.linear


def test_probe_protocol_is_the_reproduce_scale_s_with_the_given_flags_in_place():
  """`experiments.probe --protocol cpu [--lr ...] [--augment ...]` runs what E28 recorded: each
  row of its JSON lines was run with the cpu scale's settings and that row's changes."""
  import dataclasses
  import json
  from pathlib import Path

  from experiments.evaluation.probe.run import protocol_config
  from experiments.evaluation.probe.train import default_config
  assert protocol_config(None, "finetune", "force", False, lr=None, augment="dihedral") == \
      default_config("finetune", augment="dihedral")
  def recorded(name):  # the rows of a JSON-lines record in benchmarks/results/diagnosis/
    return [json.loads(line) for line in Path(f"benchmarks/results/diagnosis/{name}").read_text().splitlines()]

  def settings_of(row):  # a row's config as ProbeConfig fields (JSON made the tuples lists)
    return {k: tuple(v) if isinstance(v, list) else v for k, v in row["cfg"].items()}

  def then(cfg, optical):  # the rows ran at the classification budget before E40 doubled it
    steps, warmup = (240, 24) if optical else (600, 60)
    assert (cfg.steps, cfg.warmup_steps) == (2 * steps, 2 * warmup)
    return dataclasses.replace(cfg, steps=steps, warmup_steps=warmup)

  rows = recorded("e28_finetune_knobs.jsonl")
  assert len(rows) == 10  # GSMini 7, 9DTact 3
  for row in rows:
    changes = dict(kv.split("=") for kv in row["variant"].split(",")) if row["variant"] != "base" else {}
    cfg = protocol_config("cpu", "finetune", "classification", True, lr=float(changes.get("lr", 0)) or None,
                          augment=changes.get("augment"))
    # The rows predate the selection grids (session 22); they ran without them.
    assert cfg.augment_grid == cfg.lr_grid == ()
    settings = {k: v for k, v in dataclasses.asdict(then(cfg, True)).items() if k not in ("augment_grid", "lr_grid")}
    assert settings == settings_of(row), row
  taxel = protocol_config("cpu", "finetune", "classification", False)
  assert (taxel.steps, taxel.lr) == (1200, 3e-4)  # the taxel budget, not the optical one
  # E30 (session 22): `--protocol cpu --augment_grid none,dihedral --lr_grid A,B`.
  rows = recorded("e30_finetune_selection.jsonl")
  assert len(rows) == 8
  for row in rows:
    optical = row["sensor"] in ("gsmini", "dtact9")
    cfg = protocol_config("cpu", "finetune", "classification", optical, augment_grid=("none", "dihedral"),
                          lr_grid=(1e-4, 3e-4) if optical else (3e-4, 1e-3))
    assert dataclasses.asdict(then(cfg, optical)) == settings_of(row), row
    best = max(row["selection"]["candidates"], key=lambda c: c["val"])  # the first of ties, as argmax
    assert row["selection"]["chosen"] == {"augment": best["augment"], "lr": best["lr"]}
