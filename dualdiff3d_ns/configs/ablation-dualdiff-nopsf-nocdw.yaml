# Paper ablation (a), LLFF 3 views: DualDiff refiner, PSF off (random poses near the training cameras), CDW off (M = 1, nothing filtered); paper schedule.
# dualdiff3d-sparse-view --ablation trains all eight ablation-* presets.
method: dualdiff3d
overrides:
  pipeline.datamanager.dataparser.split.num_train_views: 3
  pipeline.datamanager.rro.refiner_mode: dualdiff
  pipeline.datamanager.rro.psf.enabled: false
  pipeline.datamanager.rro.cdw.enabled: false
