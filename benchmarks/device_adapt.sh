#!/usr/bin/env bash
# GPU call (issue 11, item 4): the scene-adaptation recipe of docs/refiner.md timed on a GPU, on LLFF fern and
# flower, at the CPU recipe's size (126x94, leave-one-out 3DGS 800 iterations, 200 fine-tuning steps) and at a
# GPU-sized one (252x189, 3000 iterations, 500 steps, 128 px crops). Each stage's results (triplets, eval JSONs,
# grids, times.txt) are packed into $OUT/results.tgz as soon as it ends, so a run stopped at its limit keeps them.
# Here first: bash benchmarks/device_adapt_prep.sh (.whl/: wheels, packed LPIPS backbones, scenes, TAEF2).
set -uo pipefail
T0=$(date +%s)
W=/tmp/adapt
. benchmarks/device_refiner_env.sh || exit 1
O_GPU="pipeline.model.num_downscales 0 pipeline.model.num_random 3000 pipeline.model.warmup_length 300 pipeline.model.refine_every 100 pipeline.model.sh_degree_interval 500 pipeline.model.stop_split_at 2500"
ADAPT="--image-residual True --lr 1e-4 --skip-lr-scale 10 --batch-size 8 --loss.lambda-gram 0.02 --no-mixed-precision --steps-per-image 0 --device cuda"

triplets() {  # $1 tag, $2 scene, $3 downscale, $4 iterations, $5 overrides
  local c="--view-counts 3 --iterations $4 --downscale-factor $3 --rasterizer-backend gsplat"
  $MT --scenes .whl/data/llff/$2 --out-dir $W/$1-loo $c --leave-one-out --model-overrides $5 > $W/$1-loo.log 2>&1
  stamp "$1: 3 leave-one-out runs"
  $MT --scenes .whl/data/llff/$2 --out-dir $W/$1-eval $c --eval-scenes $2 --model-overrides $5 > $W/$1-eval.log 2>&1
  stamp "$1: 3-view eval run"
}
adapt() {  # $1 tag, $2 mode, $3 steps, $4 crop, $5 save every
  $TR --triplets $W/$1-loo --output-dir $W/res-$1-$2 --init-weights $W/ae/final $ADAPT --mode $2 --max-steps $3 \
    --crop-size $4 --steps-per-save $5 > $W/res-$1-$2.log 2>&1
  stamp "$1: adaptation $2 $3 steps (crop $4)"
}
evaluate() {  # $1 tag, $2 intermediate checkpoints (steps); the final weights of each run are added
  local refs="autoencoder=$W/ae/final"
  local run=$W/res-$1-dualdiff
  for s in $2; do checkpoint_done $run $s && refs="$refs dualdiff-$s=$run/checkpoints/step-$(printf %07d $s)/refiner"; done
  run_finished $run && refs="$refs dualdiff-final=$run/final"
  run_finished $W/res-$1-difix && refs="$refs difix-final=$W/res-$1-difix/final"
  $EV --triplets $W/$1-eval --refiners $refs --out-json $R/eval_$1.json --out-md $R/eval_$1.md \
    --grid $R/grid_$1.jpg --device cuda > $W/eval-$1.log 2>&1 || tail -5 $W/eval-$1.log
  stamp "$1: eval"; cat $R/eval_$1.md 2>/dev/null; logs; pack
}

if [ "${QUICK:-0}" = 1 ]; then  # a short call (little device time left): the CPU-size recipe on fern alone, timed
  triplets fern fern 32 800 "$O_CPU"; pack
  taef2_base $W/fern-loo
  adapt fern dualdiff 200 64 50
  evaluate fern "50 100 150" ""
  stamp "end"; pack; exit 0
fi
# The CPU-size runs first (their timing is the comparison with the CPU), the GPU-size ones beside them: the times
# are those of runs sharing the GPU, an upper bound of each one alone.
cpu=""; for s in fern flower; do triplets $s $s 32 800 "$O_CPU" & cpu="$cpu $!"; done
for s in fern flower; do triplets g$s $s 16 3000 "$O_GPU" & done
wait $cpu
for s in fern flower; do cp $W/$s-loo/manifest.json $R/manifest_$s-loo.json; cp $W/$s-eval/manifest.json $R/manifest_$s-eval.json; done
pack
taef2_base $W/fern-loo
adapt fern dualdiff 200 64 50  # the recipe's timing: the only refiner training then, but beside the GPU-size 3DGS runs
rest=""; for s in fern flower; do adapt $s difix 200 64 50 & rest="$rest $!"; done
adapt flower dualdiff 200 64 50 & rest="$rest $!"
wait $rest
for s in fern flower; do evaluate $s "50 100 150" "" ; done
# GPU-sized: whatever of it finishes within the limit.
wait
g=""; for s in fern flower; do
  [ -f $W/g$s-eval/manifest.json ] || { echo "g$s: triplets not finished"; continue; }
  cp $W/g$s-loo/manifest.json $R/manifest_g$s-loo.json; cp $W/g$s-eval/manifest.json $R/manifest_g$s-eval.json
  adapt g$s dualdiff 500 128 100 & g="$g $!"
done
wait $g
for s in fern flower; do [ -d $W/res-g$s-dualdiff/final ] && evaluate g$s "100 200 300 400" ""; done
stamp "end"; pack
ls -la $OUT
