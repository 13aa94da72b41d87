#!/usr/bin/env bash
# Here, before benchmarks/device_adapt.sh: .whl/ = the tested wheel set of ../shared/device-wheels, the LPIPS
# backbones packed small (benchmarks/device_pack.py: VGG16 int8, AlexNet float16), fern and flower downscaled to
# images_16/ and images_32/, lego at 100x100, and the TAEF2 files. About 59 MB: with the 22 MB working tree it is over the 64 MiB
# that travel, so the call is made with dualdiff3d_ns/refiner/weights/default/ moved out of the checkout (that run
# never loads the shipped default) and put back after it.
set -euo pipefail
cd "$(dirname "$0")/.."
SHARED=${SHARED:-../shared}
PY=${PY:-python3}
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
rm -rf .whl && mkdir -p .whl
cp "$SHARED"/device-wheels/*.whl .whl/
"$PY" benchmarks/device_pack.py pack --shared "$SHARED" --out .whl --scenes fern flower --factors 16 32 --blender-scenes lego --blender-size 100
du -sh .whl
