# LLFF, 3 training views (test = every 8th image; train spaced uniformly over the rest), paper schedule.
method: dualdiff3d
overrides:
  pipeline.datamanager.dataparser.split.num_train_views: 3
