#!/usr/bin/env bash
# GPU call 2: refiner latency (alone on the GPU), then DropGaussian vs plain (fern, flower; 3 views, 10k iterations,
# seed 42). The four training runs (plain and DropGaussian on each scene) share the GPU concurrently to fit the session's device time: their quality
# figures are unaffected, their step times are marked as shared.
set -uo pipefail
. benchmarks/device_env.sh || exit 1
date -u +%FT%TZ > "$OUT/date2.txt"
timeout 150 python3 benchmarks/refiner_latency.py --budget-s 110 --skip-compile --out "$OUT/refiner_latency.json" --md "$OUT/refiner_latency.md" > /tmp/refiner.log 2>&1
tail -60 /tmp/refiner.log
TC=${TRAIN_COMPARE:-benchmarks/train_compare.py}
timeout 170 python3 $TC --data .whl/data/llff/fern --views 3 --iters ${DROP_ITERS:-10000} --methods dualdiff3d-plain --output-dir /tmp/plain_fern --out "$OUT/plain_fern.json" > /tmp/d0.log 2>&1 &
timeout 170 python3 $TC --data .whl/data/llff/fern --views 3 --iters ${DROP_ITERS:-10000} --methods dualdiff3d-plain --output-dir /tmp/drop_fern --out "$OUT/drop_fern.json" --extra --pipeline.model.drop-rate-max 0.2 > /tmp/d1.log 2>&1 &
timeout 170 python3 $TC --data .whl/data/llff/flower --views 3 --iters ${DROP_ITERS:-10000} --methods dualdiff3d-plain --output-dir /tmp/plain_flower --out "$OUT/plain_flower.json" > /tmp/d2.log 2>&1 &
timeout 170 python3 $TC --data .whl/data/llff/flower --views 3 --iters ${DROP_ITERS:-10000} --methods dualdiff3d-plain --output-dir /tmp/drop_flower --out "$OUT/drop_flower.json" --extra --pipeline.model.drop-rate-max 0.2 > /tmp/d3.log 2>&1 &
wait
for f in /tmp/d0.log /tmp/d1.log /tmp/d2.log /tmp/d3.log; do grep -A3 "^| method" $f; done
