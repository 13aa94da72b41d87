"""Jobs above both the refiner and the RRO loop: they train our nerfstudio methods to make data or measure them
(`make_triplets`; the benchmark harness). Nothing below imports this package."""
