# Plain 3DGS of the refiner's data on a CPU (docs/experiments/2026-12-15-taef2-loso.md): full resolution from the start, 3,000 random
# initial Gaussians, densification every 50 iterations from 100 to 600 of 800-iteration runs at ~126x94 (LLFF
# images_8 read at a quarter). Read by `dualdiff3d-make-triplets --model-preset refiner-triplets --iterations 800` and
# by the leave-one-out runs of dualdiff3d-adapt-refiner; the CPU benchmark's 3DGS (cpu-benchmark) starts from it.
method: dualdiff3d-plain
overrides:
  pipeline.model.num_downscales: 0
  pipeline.model.num_random: 3000
  pipeline.model.warmup_length: 100
  pipeline.model.refine_every: 50
  pipeline.model.sh_degree_interval: 200
  pipeline.model.stop_split_at: 600
