#!/usr/bin/env bash
# Last GPU call of the session (little device time left): a short refiner latency run, then plain vs DropGaussian
# on fern and flower (3 views, ITERS iterations, DropGaussian ramp = ITERS as in r_t = γ·t/T), four runs sharing the
# GPU at once (quality comparable; step times not, as marked in docs).
set -uo pipefail
. benchmarks/device_env.sh || exit 1
date -u +%FT%TZ > "$OUT/date3.txt"
timeout 110 python3 benchmarks/refiner_latency.py --budget-s 70 --skip-compile --out "$OUT/refiner_latency.json" --md "$OUT/refiner_latency.md" > /tmp/refiner.log 2>&1
tail -40 /tmp/refiner.log
TC=${TRAIN_COMPARE:-benchmarks/train_compare.py}; I=${ITERS:-3000}
for scene in fern flower; do
  timeout 110 python3 $TC --data .whl/data/llff/$scene --views 3 --iters $I --methods dualdiff3d-plain --output-dir /tmp/p_$scene --out "$OUT/plain_$scene.json" > /tmp/p_$scene.log 2>&1 &
  timeout 110 python3 $TC --data .whl/data/llff/$scene --views 3 --iters $I --methods dualdiff3d-plain --output-dir /tmp/d_$scene --out "$OUT/drop_$scene.json" --extra --pipeline.model.drop-rate-max 0.2 --pipeline.model.drop-rate-ramp $I > /tmp/d_$scene.log 2>&1 &
done
wait
for f in /tmp/p_fern.log /tmp/d_fern.log /tmp/p_flower.log /tmp/d_flower.log; do echo "$f"; grep -A3 "^| method" $f; done
