# DualDiff3D on top of DropGaussian (the paper's plug-and-play experiment), LLFF 3 views, paper schedule.
method: dualdiff3d
overrides:
  pipeline.model.drop_rate_max: 0.2
  pipeline.model.drop_rate_ramp: 10000
  pipeline.datamanager.dataparser.split.num_train_views: 3
