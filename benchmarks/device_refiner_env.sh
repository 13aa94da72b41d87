# Sourced on the GPU machine by device_adapt.sh and device_loso.sh, with T0 (start, s) and W (work folder) set:
# the offline environment (device_env.sh), the LPIPS backbones of device_pack.py unpacked for DUALDIFF3D_WEIGHTS_DIR,
# $W/results/, `stamp` (a line of times.txt, seconds since T0), `logs` (the tail of every $W/*.log into results/logs)
# `pack` ($OUT/results.tgz, replaced atomically), what counts as complete weights of a training, and the untrained
# TAEF2 base both scripts start from.
. benchmarks/device_env.sh || return 1
python3 benchmarks/device_pack.py unpack --src .whl --weights-dir /tmp/weights || return 1
export DUALDIFF3D_WEIGHTS_DIR=/tmp/weights OMP_NUM_THREADS=2
R=$W/results; mkdir -p "$R"
date -u +%FT%TZ > "$R/date.txt"; nvidia-smi --query-gpu=name --format=csv,noheader >> "$R/date.txt"
stamp() { echo "$1 $(( $(date +%s) - T0 )) s" | tee -a "$R/times.txt"; }
# tar exits 1 when a file changed while read (a background stamp): the archive is still usable.
pack() { tar -czf "$OUT/r.tmp" -C "$W" results; [ $? -le 1 ] && mv "$OUT/r.tmp" "$OUT/results.tgz"; }
logs() { mkdir -p "$R/logs"; for f in "$W"/*.log; do [ -f "$f" ] && tail -n 40 "$f" > "$R/logs/$(basename "$f")"; done; }
MT="python3 -m dualdiff3d_ns.jobs.make_triplets"
TR="python3 -m dualdiff3d_ns.refiner.train.trainer"
EV="python3 -m dualdiff3d_ns.refiner.train.evaluate"
# make-triplets' plain-3DGS overrides of the CPU recipe (docs/refiner.md), 800 iterations.
O_CPU="pipeline.model.num_downscales 0 pipeline.model.num_random 3000 pipeline.model.warmup_length 100 pipeline.model.refine_every 50 pipeline.model.sh_degree_interval 200 pipeline.model.stop_split_at 600"
# A training run RUN (its output dir; its log is RUN.log) has complete weights: checkpoint STEP once its
# trainer_state.pt exists (written last), final/ once the trainer's last line names it.
checkpoint_done() { [ -f "$1/checkpoints/step-$(printf %07d "$2")/trainer_state.pt" ]; }
run_finished() { grep -qs "weights in" "$1.log"; }
taef2_base() {  # $1 a triplets folder (0 steps read none of it): the untrained TAEF2 refiner in $W/ae/final
  $TR --triplets "$1" --output-dir $W/ae --size taef2 --autoencoder-weights .whl/taef2 --max-steps 0 > $W/ae.log 2>&1
  stamp "untrained TAEF2 base"
}
