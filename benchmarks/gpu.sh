#!/usr/bin/env bash
# GPU readiness check, one script, under 10 minutes on one GPU.
#
# On a CUDA machine: synthesise a small dataset, crop it at 128 px, train the *paper* preset for a few
# hundred steps with bf16 autocast, then predict the test split and report the measured seconds per image
# (the BOP CSV's `time`) and the inference benchmark on the GPU. Without CUDA the same steps run with the
# smoke preset and tiny sizes (CUDA parts skipped), so CI executes this script too.
#
# Usage: bash benchmarks/gpu.sh [OUT]        (prints one JSON object at the end)
set -euo pipefail
OUT=${1:-$(mktemp -d -t cvampose-gpu-XXXXXX)}
mkdir -p "$OUT"

INFO=$(cvampose info --json)   # versions, device, threads: part of the record, and says whether CUDA is here
echo "$INFO" >&2
if [ "$(python3 -c 'import json, sys; print(json.load(sys.stdin)["device"])' <<<"$INFO")" = cuda ]; then
  # the published method (recipe paper) on the published network
  DEVICE=cuda; PRESET=paper; SIZE=128; TRAIN_IMAGES=300; EPOCHS=12; BATCH=64; EXTRA=(--bf16 --loader-workers 4)
  RECIPE=paper; HEAD_EPOCHS=300
else
  echo "gpu.sh: no CUDA device: running the CPU smoke version (CUDA parts skipped)" >&2
  DEVICE=cpu; PRESET=smoke; SIZE=16; TRAIN_IMAGES=0; EPOCHS=1; BATCH=32; EXTRA=()
  RECIPE=cpu; HEAD_EPOCHS=5
fi

if [ "$TRAIN_IMAGES" -gt 0 ]; then
  cvampose synth "$OUT/data" --preset demo --train-images "$TRAIN_IMAGES" --test-images 20 --seed 1
else
  cvampose synth "$OUT/data" --preset tiny --seed 1
fi
DET="$OUT/data/detections/synth-detector_test.json"
cvampose preprocess "$OUT/data" --split train_pbr --out "$OUT/store" --size "$SIZE" --recipe "$RECIPE" --quiet
cvampose preprocess "$OUT/data" --split test --detections "$DET" --out "$OUT/store" --size "$SIZE" --recipe "$RECIPE" --quiet

start=$(date +%s.%N)
cvampose train cvae "$OUT/store" --out "$OUT/run" --recipe "$RECIPE" --preset "$PRESET" --epochs "$EPOCHS" \
  --batch-size "$BATCH" --device "$DEVICE" "${EXTRA[@]}" --quiet
train_s=$(python -c "import time; print(round(time.time() - $start, 1))")
cvampose train heads "$OUT/run" --recipe "$RECIPE" --epochs "$HEAD_EPOCHS" --device "$DEVICE" --quiet
cvampose predict "$OUT/run" "$OUT/data" --split test --detections "$DET" \
  --out "$OUT/run/results/cvam_data-test.csv" --device "$DEVICE" --quiet
cvampose evaluate "$OUT/data" "$OUT/run/results/cvam_data-test.csv" --out "$OUT/run/eval/cvam.json" >/dev/null

python - "$OUT" "$DEVICE" "$PRESET" "$train_s" <<'PY'
import csv, json, sys
from pathlib import Path
out, device, preset, train_s = Path(sys.argv[1]), sys.argv[2], sys.argv[3], float(sys.argv[4])
metrics = list(csv.DictReader(open(out / "run" / "cvae" / "metrics.csv")))
times = {}
for row in csv.DictReader(open(out / "run" / "results" / "cvam_data-test.csv")):
    times[(row["scene_id"], row["im_id"])] = float(row["time"])
manifest = json.loads((out / "store" / "train" / "manifest.json").read_text())
batch = int(json.loads((out / "run" / "config.json").read_text())["train"]["batch_size"])
steps = len(metrics) * -(-manifest["count"] // batch)
result = {
    "device": device, "preset": preset, "train_crops": manifest["count"], "epochs": len(metrics),
    "approx_steps": steps, "train_seconds": train_s,
    "final_val_loss": float(metrics[-1].get("val_loss", "nan")) if metrics else None,
    "predict_s_per_image_mean": sum(times.values()) / max(len(times), 1), "images": len(times),
    "AR": json.loads((out / "run" / "eval" / "cvam.json").read_text())["AR"],
}
if device == "cuda":  # network time of one image of 8 detections, fp32 and bf16 autocast
    import time, torch
    from cvampose.run.folder import Run
    cvae = Run(out / "run").load_cvae(device="cuda").eval()
    S, L = cvae.config.input_size, cvae.config.num_labels
    x = torch.rand(8, 3, S, S, device="cuda")
    y = torch.nn.functional.one_hot(torch.arange(8, device="cuda") % L, L).float()
    for name, bf16 in (("fp32", False), ("bf16", True)):
        with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
            for _ in range(5):
                cvae.encode(x, y)
            torch.cuda.synchronize(); t0 = time.perf_counter()
            for _ in range(50):
                cvae.encode(x, y)
            torch.cuda.synchronize()
        result[f"encoder_ms_per_image_8_{name}"] = (time.perf_counter() - t0) / 50 * 1e3
print(json.dumps(result, indent=2))
PY
