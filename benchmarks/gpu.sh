#!/usr/bin/env bash
# The paper's step on one GPU: htt_paper.py at batch 256 in bfloat16 and float32, as JSON.
#
# Usage (from anywhere; runs in the repository root):
#   benchmarks/gpu.sh [OUT_DIR]               # default OUT_DIR: $OUT, else benchmarks/results/gpu
#   PYTHON=python3 BATCH=256 STEPS=10 benchmarks/gpu.sh /tmp/gpu
#   BATCH=4 CONFIG=experiments/configs/htt_tiny.py PEAK_SIZES=256,512 benchmarks/gpu.sh /tmp/x  # CPU smoke
#
# Writes OUT_DIR/peak.json (measured matmul peak, float32 and bfloat16), one
# OUT_DIR/step_<dtype>.json per dtype (benchmarks.step: compile time, median step time, samples/s,
# analytic FLOPs, MFU against that peak, peak device memory) and OUT_DIR/summary.json. Sized to
# finish within 5 minutes on an H100/H200: one phase (alpha > 0), 10 timed steps, each run capped
# by TIMEOUT seconds so one slow compile cannot eat the budget of the other.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT_DIR=${1:-${OUT:-benchmarks/results/gpu}}
PYTHON=${PYTHON:-python3}
CONFIG=${CONFIG:-experiments/configs/htt_paper.py}
BATCH=${BATCH:-256}
STEPS=${STEPS:-10}
TIMEOUT=${TIMEOUT:-130}
DTYPES=${DTYPES:-"bfloat16 float32"}
PEAK_SIZES=${PEAK_SIZES:-4096,8192}  # square matmul sides of the peak (an accelerator's sizes)
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$OUT_DIR"

missing=$("$PYTHON" - <<'EOF'
import importlib.util
need = ["jax", "flax", "optax", "ml_collections", "absl", "orbax.checkpoint", "numpy"]
print(" ".join(m for m in need if importlib.util.find_spec(m.split(".")[0]) is None))
EOF
)
if [ -n "$missing" ]; then
  echo "gpu.sh: $PYTHON lacks: $missing (carry them as wheels; see the device notes)" >&2
  exit 2
fi
"$PYTHON" -c "import jax; print('devices:', jax.devices())" || exit 2

start=$(date +%s)
timeout "$TIMEOUT" "$PYTHON" -m benchmarks.peak --dtypes float32,bfloat16 --sizes "$PEAK_SIZES" \
  --no_model_shapes > "$OUT_DIR/peak.json" || echo "gpu.sh: peak failed (rc $?)" >&2
for dtype in $DTYPES; do
  timeout "$TIMEOUT" "$PYTHON" -m benchmarks.step --config "$CONFIG" --config.batch_size="$BATCH" \
    --config.model.dtype_mm="$dtype" --phases=align --steps="$STEPS" --warmup=2 \
    --peak_sizes="$PEAK_SIZES" --json --out "$OUT_DIR/step_$dtype.json" > /dev/null \
    || echo "gpu.sh: step $dtype failed or timed out (rc $?)" >&2
done

"$PYTHON" - "$OUT_DIR" "$(( $(date +%s) - start ))" <<'EOF'
import json, os, sys
out, wall = sys.argv[1], int(sys.argv[2])
summary = {"wall_s": wall}
for name in sorted(os.listdir(out)):
  if name.startswith("step_") and name.endswith(".json"):
    r = json.load(open(os.path.join(out, name)))
    a = r["phases"]["align"]
    summary[name[5:-5]] = {
        "device": r["device_kind"], "batch_size": r["batch_size"], "compile_s": round(r["compile_s"], 1),
        "step_ms": round(a["step_s_median"] * 1e3, 2), "samples_per_s": round(a["samples_per_s"], 1),
        "tflops": round(a["achieved_gflops"] / 1e3, 3), "peak_tflops": round((r.get("peak_gflops") or 0) / 1e3, 3),
        "mfu": a.get("mfu"), "peak_memory_bytes": r["memory"].get("device_peak_bytes_in_use",
                                                                   r["memory"].get("xla_peak_estimate"))}
tmp = os.path.join(out, "summary.json.tmp")
json.dump(summary, open(tmp, "w"), indent=1)
os.replace(tmp, os.path.join(out, "summary.json"))
print(json.dumps(summary, indent=1))
EOF
