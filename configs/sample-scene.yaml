# The embedded sample scene (dualdiff3d-sample OUT_DIR): small enough for a 2-core CPU in a few minutes.
method: dualdiff3d-plain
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
  optimizers.means.scheduler.max_steps: 300
