#!/usr/bin/env bash
# GPU call 1 (foundation issue): rasterizer parity, then dualdiff3d-plain vs splatfacto on fern (3 views, random
# init, 10k iterations, seed 42, same split). Results land in $OUT.
set -uo pipefail
. benchmarks/device_env.sh || exit 1
date -u +%FT%TZ > "$OUT/date.txt"
timeout 90 python3 benchmarks/raster_parity.py --out "$OUT/raster_parity.json" --absgrad 2>&1 | tail -25
timeout 450 python3 ${TRAIN_COMPARE:-benchmarks/train_compare.py} --data .whl/data/llff/fern --views 3 --iters 10000 \
  --methods dualdiff3d-plain splatfacto --output-dir /tmp/runs --out "$OUT/train_compare.json" 2>&1 | grep -v "^+" | tail -20
