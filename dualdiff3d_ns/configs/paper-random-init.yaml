# DualDiff3D as the paper's tables run it: random initial points in the training frustums' box (the default
# initialisation is triangulated from the training views; docs/results.md, "Initialisation").
method: dualdiff3d
overrides:
  pipeline.model.init: random
