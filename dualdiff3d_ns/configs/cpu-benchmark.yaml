# 3DGS of the CPU benchmark scale (dualdiff3d-sparse-view --scale cpu: its --set fields of every row, 600 iterations
# at 126x94): the refiner-triplets recipe on the torch rasterizer with densification stopped at 300 instead of 600,
# which holds fern at about 4.5k Gaussians. Densifying to 500 (with a doubled gradient threshold) grew 15.5k Gaussians
# at 0.8 s a step, too slow for the table's 60 minutes on 2 cores (2026-12-17).
method: refiner-triplets
overrides:
  pipeline.model.rasterizer_backend: torch
  pipeline.model.stop_split_at: 300
