# DropGaussian (CVPR 2025) as the base model: random Gaussian dropping with 1/(1-r) compensation, r_t = 0.2*t/10k.
# Plain sparse-view 3DGS otherwise (refinement off), LLFF 3 views.
method: dualdiff3d-plain
overrides:
  pipeline.model.drop_rate_max: 0.2
  pipeline.model.drop_rate_ramp: 10000
  pipeline.datamanager.dataparser.split.num_train_views: 3
