#!/usr/bin/env bash
# Assemble what the GPU machine needs into .whl/ (it has no network): the tested wheel set from
# ../shared/device-wheels, peft, and either (default) a TORCH_HOME with the AlexNet backbone for LPIPS and the scenes
# SCENES (default llff/fern) as they are, or (REFINER=1, the campaign's refiner steps f and g) the LPIPS backbones
# packed small (benchmarks/device_pack.py: VGG16 int8, AlexNet float16), fern and flower downscaled to images_16/
# and images_32/, lego at 100x100, and the TAEF2 files. Then, on the device (see docs/benchmarks.md):
#   . benchmarks/device_env.sh && python3 benchmarks/gpu_campaign.py --out $OUT --deadline-minutes 8.3
# .whl/ must be ignored by git (.git/info/exclude) and named in the device call's `carry`. With REFINER=1 it is
# about 59 MB: with the working tree that is over the 64 MiB that travel, so make that call with
# dualdiff3d_ns/refiner/weights/default/ moved out of the checkout (steps f and g never load the shipped default)
# and put it back after.
set -euo pipefail
cd "$(dirname "$0")/.."
SHARED=${SHARED:-../shared}
PY=${PY:-python3}
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
rm -rf .whl && mkdir -p .whl/data
cp "$SHARED"/device-wheels/*.whl .whl/
# peft is pure Python; its own dependencies (transformers, accelerate, safetensors, ...) are in the GPU image.
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 -d .whl peft==0.22.0
# No wheel of this package: benchmarks/device_env.sh installs it from the travelling working tree (carry limit).
if [ "${REFINER:-0}" = 1 ]; then
  "$PY" benchmarks/device_pack.py pack --shared "$SHARED" --out .whl --scenes fern flower --factors 16 32 \
    --blender-scenes lego --blender-size 100
else
  TORCH_HOME=.whl/torch_home "$PY" -m dualdiff3d_ns.perceptual --weights-dir "$SHARED/weights" --backbones alexnet
  for scene in ${SCENES:-llff/fern}; do
    mkdir -p ".whl/data/$(dirname "$scene")" && cp -r "$SHARED/data/$scene" ".whl/data/$scene"
  done
fi
du -sh .whl
