# Paper ablation (b), LLFF 3 views: Difix-mode refiner, PSF on, CDW off (M = 1, nothing filtered); paper schedule.
# dualdiff3d-sparse-view --ablation trains all eight ablation-* presets.
method: dualdiff3d
overrides:
  pipeline.datamanager.dataparser.split.num_train_views: 3
  pipeline.datamanager.rro.refiner_mode: difix
  pipeline.datamanager.rro.psf.enabled: true
  pipeline.datamanager.rro.cdw.enabled: false
