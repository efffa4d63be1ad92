"""E35 (a one-off diagnosis, not a project module).

1. Which bands of `sim_learnability`'s 9DTact power group carry the object: its softmax on each
   of the 8 radial bands alone, on all but it, and the band's between-class / within-class
   variance ratio on the train fold.
2. The whitening gains: for each optical sensor, 1/sqrt(the mean power spectrum of the model's
   96-px input over the classification train fold, averaged over rings of integer radius),
   scaled to keep the input's total power. Writes an .npz that `e35_whitening.patch` reads
   from $HTT_WHITEN.

  python benchmarks/results/diagnosis/e35_whitening_gains.py --data D --out gains96.npz
"""

import argparse

import numpy as np

from benchmarks import sim_learnability as sl
from data_pipelines.store import hpt_store
from experiments.evaluation.probe.data import read_fold
from experiments.evaluation.raw_features import feature_groups, stored_features

ap = argparse.ArgumentParser()
ap.add_argument("--data", required=True)
ap.add_argument("--out", required=True)
ap.add_argument("--image_size", type=int, default=96)
args = ap.parse_args()

ds = hpt_store.open_dataset(args.data)
tr, te = (sl._subsample(ds.windows("classification", fold, ("dtact9",)), ds, 2) for fold in ("train", "test"))
ftr, fte = stored_features(ds, "dtact9", tr), stored_features(ds, "dtact9", te)
ytr, yte = ds.labels(tr, "dtact9")["object_id"], ds.labels(te, "dtact9")["object_id"]


def top1(cols):
  a, b = sl._standardise(ftr[:, cols], fte[:, cols])
  return 100 * float(np.mean(sl.predict(sl.softmax_regression(a, ytr, 20), b) == yte))


bands = list(feature_groups(ds.sensor_specs["dtact9"])["power"])
print(f"9DTact power group {top1(bands):.1f} %")
for k, c in enumerate(bands):
  v = ftr[:, c]
  f = np.var([v[ytr == j].mean() for j in range(20)]) / np.mean([v[ytr == j].var() for j in range(20)])
  print(f"  band {k}: alone {top1([c]):.1f} %, all bands but it {top1([b for b in bands if b != c]):.1f} %, "
        f"between / within class variance {f:.2f}")
n = args.image_size
fy, fx = np.fft.fftfreq(n)[:, None], np.fft.rfftfreq(n)[None, :]
ring = np.rint(np.sqrt(fx ** 2 + fy ** 2) * n).astype(int)
gains = {}
for sensor in ("dtact9", "gsmini"):
  x = read_fold(args.data, "classification", sensor, "train", image_size=n).x   # [B, T, H, W, 3]
  power = (np.abs(np.fft.rfft2(x.mean(-1))) ** 2).mean((0, 1))                 # [H, W // 2 + 1]
  profile = np.array([power[ring == k].mean() for k in range(ring.max() + 1)])
  g = 1 / np.sqrt(profile[ring])
  g *= np.sqrt(power.sum() / (power * g ** 2).sum())
  share = power[ring <= 2].sum() / power.sum()
  print(f"{sensor}: {100 * share:.1f} % of the input's power within 2 cycles per image; "
        f"gain {g[0, 0]:.3f} at DC, {g[0, n // 2]:.2f} at Nyquist")
  gains[sensor] = g.astype(np.float32)
np.savez(args.out, **gains)
