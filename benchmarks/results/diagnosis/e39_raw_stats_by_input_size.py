"""E39 (a one-off diagnosis, not a project module): `sim_learnability`'s raw statistics, by
group, of the model's optical input at several image sizes (9DTact, GSMini; every 2nd window of
each episode, as `sim_learnability` reads the stored frames).

  python benchmarks/results/diagnosis/e39_raw_stats_by_input_size.py D OUT.json
"""

import json
import sys

import numpy as np

from benchmarks import sim_learnability as sl
from data_pipelines.store import hpt_store
from experiments.evaluation.probe.data import read_fold
from experiments.evaluation.raw_features import feature_groups, input_features

data, out_path = sys.argv[1], sys.argv[2]
ds = hpt_store.open_dataset(data)
out = {}
for sensor in ("dtact9", "gsmini"):
  spec = ds.sensor_specs[sensor]
  groups = [("all", None)] + list(feature_groups(spec).items())
  for size in (64, 96, 128, 160, 192):
    folds = {}
    for fold in ("train", "test"):
      f = read_fold(data, "classification", sensor, fold, image_size=size)
      idx = np.searchsorted(f.window_ids, sl._subsample(f.window_ids, ds, 2))
      folds[fold] = (input_features(spec, f.x[idx], ds.norm_stats[sensor]), f.y[idx])
    (ftr, ytr), (fte, yte) = folds["train"], folds["test"]
    row = {}
    for name, cols in groups:
      cols = np.arange(ftr.shape[1]) if cols is None else cols
      a, b = sl._standardise(ftr[:, cols], fte[:, cols])
      row[name] = round(100 * float(np.mean(sl.predict(sl.softmax_regression(a, ytr, 20), b) == yte)), 1)
    out[f"{sensor}/{size}"] = row
    print(sensor, size, row, flush=True)
with open(out_path, "w") as fh:
  json.dump(out, fh, indent=1)
