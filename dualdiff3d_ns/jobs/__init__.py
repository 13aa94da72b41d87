"""Jobs that sit above both the refiner and the RRO loop: they drive whole trainings and evaluations through the
console scripts (e.g. the sparse-view benchmark), and ship with the package so a plain ``pip install`` runs them."""
