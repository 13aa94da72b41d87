#!/usr/bin/env bash
# The embedded refiner's recipe (docs/refiner.md, "The embedded refiner"), for a 2-core CPU:
#   1. triplets of the procedural family: dualdiff3d-sample scenes of seeds 1-16 for training and 100-103 held out
#      (the README's sample scene is seed 0 and is never read), each trained as plain 3DGS with the sample-scene
#      preset's model and schedule up to the RRO phase's start (its rro.refine_start), on 3 and on 6 views, every
#      other view rendered;
#   2. the untrained TAEF2 refiner (pretrained autoencoder, zero UNet outputs);
#   3. from it, the image-residual refiner (the identity at initialisation) trained on the training triplets with
#      an L2 loss on 120 px crops (LPIPS and Gram terms off: with them it fell below its input renders);
#   4. that refiner fine-tuned on the same triplets with a learning rate that decays (cosine from 1e-4 to 1e-5,
#      FINE_STEPS steps; the first stage's rate is constant);
#   5. its evaluation on the held-out scenes (WORK/eval.json, eval.md, eval.png), and its weights in float16 in
#      WORK/fine/final: copy that folder to dualdiff3d_ns/refiner/weights/embedded/ to ship it.
# Usage: TAEF2=DIR [WORK=outputs/embedded-refiner] [STEPS=1500] [FINE_STEPS=500] bash benchmarks/embedded_refiner.sh
# TAEF2 is the folder holding taef2_encoder.pth and taef2_decoder.pth (madebyollin/taesd, MIT licence). The
# evaluation's LPIPS-alex needs its AlexNet backbone: offline, DUALDIFF3D_WEIGHTS_DIR names the folder holding
# lpips_alexnet.npz, as in the README. A rerun reuses finished triplet runs. Measured times: docs/refiner.md.
set -euo pipefail
TAEF2=${TAEF2:?set TAEF2 to the folder holding taef2_encoder.pth and taef2_decoder.pth}
WORK=${WORK:-outputs/embedded-refiner}
STEPS=${STEPS:-1500}
FINE_STEPS=${FINE_STEPS:-500}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}  # one thread per job: two jobs fill two cores
PRESET=sample-scene
ITERATIONS=$(python3 -c "from dualdiff3d_ns.presets import preset_overrides as p
print(p('$PRESET')['pipeline.datamanager.rro.refine_start'])")

triplets() {  # OUT FIRST_SEED COUNT [held-out scene names...]
  local out=$1 first=$2 count=$3
  shift 3
  dualdiff3d-make-triplets --procedural-scenes "$count" --procedural-first-seed "$first" --out-dir "$out" \
    --view-counts 3 6 --iterations "$ITERATIONS" --downscale-factor 1 --model-preset "$PRESET" \
    --eval-scenes "$@" > "$out.log" 2>&1
}
mkdir -p "$WORK"
start=$(date +%s)
triplets "$WORK/train-a" 1 8 & a=$!
triplets "$WORK/train-b" 9 8 & b=$!
wait "$a" && wait "$b"
triplets "$WORK/held-a" 100 2 procedural-100 procedural-101 & a=$!
triplets "$WORK/held-b" 102 2 procedural-102 procedural-103 & b=$!
wait "$a" && wait "$b"
dualdiff3d-make-triplets --merge "$WORK/train-a" "$WORK/train-b" --out-dir "$WORK/train" --eval-scenes
dualdiff3d-make-triplets --merge "$WORK/held-a" "$WORK/held-b" --out-dir "$WORK/held-out" \
  --eval-scenes procedural-100 procedural-101 procedural-102 procedural-103
echo "embedded_refiner.sh: triplets in $(( $(date +%s) - start )) s"

export OMP_NUM_THREADS=2
dualdiff3d-train-refiner --triplets "$WORK/train" --output-dir "$WORK/untrained" --size taef2 \
  --autoencoder-weights "$TAEF2" --max-steps 0
# Both stages: the image-residual refiner, an L2 loss on 120 px crops (LPIPS and Gram off), float16 weights.
STAGE=(--triplets "$WORK/train" --image-residual True --mode dualdiff --skip-lr-scale 10 --batch-size 8 --crop-size 120
  --loss.lambda-lpips 0 --loss.lambda-gram 0 --color-jitter 0.2 --steps-per-image 0 --final-dtype float16)
dualdiff3d-train-refiner "${STAGE[@]}" --output-dir "$WORK/refiner" --init-weights "$WORK/untrained/final" \
  --lr 3e-4 --max-steps "$STEPS" --steps-per-save 500
echo "embedded_refiner.sh: refiner trained, $(( $(date +%s) - start )) s in all"
dualdiff3d-train-refiner "${STAGE[@]}" --output-dir "$WORK/fine" --init-weights "$WORK/refiner/final" \
  --lr 1e-4 --lr-schedule cosine --lr-final-ratio 0.1 --max-steps "$FINE_STEPS" --steps-per-save 250
echo "embedded_refiner.sh: refiner fine-tuned, $(( $(date +%s) - start )) s in all"
dualdiff3d-eval-refiner --triplets "$WORK/held-out" --refiners first-stage="$WORK/refiner/final" \
  embedded="$WORK/fine/final" --out-json "$WORK/eval.json" --out-md "$WORK/eval.md" --grid "$WORK/eval.png"
echo "embedded_refiner.sh: done in $(( $(date +%s) - start )) s; weights: $WORK/fine/final"
