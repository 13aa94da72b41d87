# The recipe of dualdiff3d-adapt-refiner (a job preset: dotted overrides of AdaptRefinerConfig, its CLI defaults), as
# measured in docs/experiments/2026-12-17-scene-adaptation.md: leave-one-out 3DGS of the refiner-triplets recipe,
# 800 iterations; then 100 fine-tuning steps at lr 1e-4 (the zero-initialised skip convs 10x faster), batch 8, 64 px
# crops, Gram weight 0.02 (scaled to the crop, see RefinerLossConfig). The study ran on LLFF at 126x94
# (--downscale-factor 32); the job's default reads the scene's images_8/.
# 100 steps, not 200: with the image-residual base, fern gained up to 200 steps (+0.26 / +0.44 dB over the renders at
# 100 / 200) while flower (-0.10 / -0.53 dB) and lego lost more the longer it ran, and adaptation may not read the
# held-out views that would choose the count per scene. image_residual is left to the base weights (a refiner
# trained without it is not the identity with it on).
job: dualdiff3d-adapt-refiner
overrides:
  iterations: 800
  model_preset: refiner-triplets
  train.lr: 1.0e-4
  train.skip_lr_scale: 10.0
  train.batch_size: 8
  train.crop_size: 64
  train.max_steps: 100
  train.steps_per_save: 25
  train.steps_per_image: 0
  train.loss.lambda_gram: 0.02
