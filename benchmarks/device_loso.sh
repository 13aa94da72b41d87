#!/usr/bin/env bash
# GPU call (issue 11, items 2, 3, 5, 6): can a scene-independent default refiner beat the renders on a scene it never
# saw, given a GPU's budget? Triplets of fern, flower (126x94) and lego (100x100) from plain 3DGS on 3 / 6 / 9 views,
# 800 iterations, seeds 0 and 1; the image-residual TAEF2 refiner (identity at step 0) trained leave-one-scene-out
# (the held-out scene's images never seen; it is scored on its seed-0 triplets), DualDiff and Difix-mode, and once
# on all three scenes (the candidate default, saved in float16 to $OUT). Results: $OUT/results.tgz (eval JSONs and
# tables, grids, manifests, times, log tails), refreshed as each stage ends; the held-out triplets: triplets_*.tar.
# Here first: bash benchmarks/device_adapt_prep.sh.
set -uo pipefail
T0=$(date +%s)
W=/tmp/loso
. benchmarks/device_refiner_env.sh || exit 1
STEPS=${STEPS:-1500}; SAVE=${SAVE:-500}; TRAIN_UNTIL=${TRAIN_UNTIL:-420}  # s after the start: trainings stopped there
TRAIN="--image-residual True --lr 1e-4 --skip-lr-scale 10 --batch-size 16 --crop-size 64 --loss.lambda-gram 0.02 --color-jitter 0.2 --max-steps $STEPS --steps-per-save $SAVE --no-mixed-precision --steps-per-image 0 --device cuda"
path() { case $1 in lego) echo .whl/data/nerf_synthetic/lego;; *) echo .whl/data/llff/$1;; esac; }
scale() { case $1 in lego) echo "";; *) echo "--downscale-factor 32";; esac; }

# Seed 1 runs on a link named <scene>_s1, so that its triplet files (named after the scene folder) do not collide
# with seed 0's in the merged folds.
mkdir -p $W/scenes
for s in fern flower lego; do ln -sfn $PWD/$(path $s) $W/scenes/$s; ln -sfn $PWD/$(path $s) $W/scenes/${s}_s1; done
for s in fern flower lego; do for seed in 0 1; do
  name=$s; [ $seed = 1 ] && name=${s}_s1
  ( $MT --scenes $W/scenes/$name --out-dir $W/t-$s-$seed --view-counts 3 6 9 --iterations 800 $(scale $s) --seed $seed \
      --rasterizer-backend gsplat --model-overrides $O_CPU > $W/t-$s-$seed.log 2>&1; stamp "triplets $s seed $seed" ) &
done; done
wait
logs
for s in fern flower lego; do for seed in 0 1; do cp $W/t-$s-$seed/manifest.json $R/manifest_$s-$seed.json; done; done
# The held-out sets (seed 0) come back one tar per scene: together they are too large for results.tgz's 16 MiB.
for s in fern flower lego; do tar -cf $OUT/triplets_$s.tar -C $W t-$s-0/manifest.json $(cd $W && ls t-$s-0/*.npz); done
pack
taef2_base $W/t-fern-0
for h in fern flower lego; do
  src=""; for s in fern flower lego; do [ $s = $h ] && src="$src $W/t-$s-0" || src="$src $W/t-$s-0 $W/t-$s-1"; done
  $MT --merge $src --out-dir $W/fold-$h --eval-scenes $h > $W/merge-$h.log 2>&1 || tail -3 $W/merge-$h.log
done
$MT --merge $W/t-fern-0 $W/t-fern-1 $W/t-flower-0 $W/t-flower-1 $W/t-lego-0 $W/t-lego-1 --out-dir $W/fold-all > $W/merge-all.log 2>&1 || tail -3 $W/merge-all.log
stamp "merged"
left=$(( TRAIN_UNTIL - ($(date +%s) - T0) ))
if [ $left -lt 60 ]; then echo "only $left s left before TRAIN_UNTIL: no training"; logs; pack; exit 1; fi
for h in fern flower lego; do for m in dualdiff difix; do
  ( timeout $left $TR --triplets $W/fold-$h --output-dir $W/r-$h-$m --init-weights $W/ae/final --mode $m $TRAIN > $W/r-$h-$m.log 2>&1
    stamp "fold $h $m trained"; echo "fold $h $m: $(grep "steps/s" $W/r-$h-$m.log | tail -1)" >> $R/times.txt ) &
done; done
( timeout $left $TR --triplets $W/fold-all --output-dir $W/r-all-dualdiff --init-weights $W/ae/final --mode dualdiff $TRAIN > $W/r-all-dualdiff.log 2>&1
  stamp "all-scenes dualdiff trained" ) &
wait
logs; pack
# The weights that are complete (a training stopped at TRAIN_UNTIL has fewer).
for h in fern flower lego; do
  refs="autoencoder=$W/ae/final"
  for m in dualdiff difix; do
    run=$W/r-$h-$m
    for s in $(seq $SAVE $SAVE $((STEPS - 1))); do
      checkpoint_done $run $s && refs="$refs $m-$s=$run/checkpoints/step-$(printf %07d $s)/refiner"; done
    run_finished $run && refs="$refs $m-$STEPS=$run/final"
  done
  ( $EV --triplets $W/fold-$h --refiners $refs --out-json $R/loso_$h.json --out-md $R/loso_$h.md --grid $R/grid_$h.jpg \
      --device cuda > $W/eval-$h.log 2>&1 || tail -5 $W/eval-$h.log; stamp "eval $h" ) &
done
# The all-scenes refiner's complete checkpoints in float16 (8.7 MB each; a file from $OUT may hold 16 MiB), one
# tar each: with log.txt, results.tgz and the 3 triplet tars, 8 files at most for SAVE = STEPS / 3.
run=$W/r-all-dualdiff; exports=""
run_finished $run && exports="final=$run/final"
for s in $(seq $SAVE $SAVE $((STEPS - 1))); do  # the checkpoint of step STEPS is final/
  checkpoint_done $run $s && exports="$exports step-$s=$run/checkpoints/step-$(printf %07d $s)/refiner"; done
python3 - "$W/fp16" $exports <<'EOF'
import sys, shutil
from pathlib import Path
from safetensors.torch import load_file, save_file
out = Path(sys.argv[1])
for item in sys.argv[2:]:  # NAME=FOLDER of our refiner format
    name, folder = item.split("=", 1)
    (out / name).mkdir(parents=True, exist_ok=True)
    shutil.copy2(Path(folder) / "config.json", out / name / "config.json")
    save_file({k: v.half() for k, v in load_file(Path(folder) / "model.safetensors").items()}, out / name / "model.safetensors")
EOF
for d in $W/fp16/*; do [ -d $d ] && tar -cf $OUT/all_$(basename $d).tar -C $W/fp16 $(basename $d); done
wait
cat $R/loso_*.md
stamp "end"; pack
ls -la $OUT
