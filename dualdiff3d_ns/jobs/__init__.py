"""Jobs above both the refiner and the RRO loop: they train our nerfstudio methods to make data or measure them
(`make_triplets`, `adapt_refiner`, the sparse-view benchmark in `benchmarks/`); they ship with the package, so a
plain ``pip install`` runs them. Nothing below imports this package."""
