"""Probes of a backbone on labelled windows.

  data     a task's folds read through the pipeline
  heads    linear and MLP heads, task losses
  train    linear probes (weight decay chosen on val) and finetuning (LP-FT option)
  metrics  accuracy, per-axis force MAE, macro and per-class F1
  report   result.json / result.md and pictures
  run      one probe job: methods x seeds (`python -m experiments.probe`)
"""
