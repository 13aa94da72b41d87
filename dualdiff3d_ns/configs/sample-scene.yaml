# The embedded sample scene (dualdiff3d-sample OUT_DIR): DualDiff3D sized for a 2-core CPU (a few minutes).
# 150 plain iterations, then refinement rounds at 150, 200, 250 with validation every 10 iterations.
method: dualdiff3d
overrides:
  max_num_iterations: 300
  steps_per_save: 300
  steps_per_eval_image: 100
  steps_per_eval_all_images: 100000  # no full eval during the short run; ns-eval does it
  pipeline.datamanager.dataparser.downscale_factor: 1   # the sample scene is written at its final size in images/
  pipeline.datamanager.dataparser.split.num_train_views: 6
  pipeline.model.rasterizer_backend: torch
  pipeline.model.num_random: 4000
  pipeline.model.num_downscales: 0      # 160x120 is already small: no coarse-to-fine
  pipeline.model.warmup_length: 100
  pipeline.model.refine_every: 50
  pipeline.model.sh_degree_interval: 100
  pipeline.model.stop_split_at: 250
  optimizers.means.scheduler.max_steps: 150
  pipeline.datamanager.rro.refine_start: 150
  pipeline.datamanager.rro.refine_every: 50
  pipeline.datamanager.rro.validate_every: 10
  pipeline.datamanager.rro.psf.num_candidates: 4
  pipeline.datamanager.rro.refiner_weights: embedded  # the refiner shipped in the package, trained on this family
