"""dualdiff3d-ns: DualDiff3D (sparse-view 3D Gaussian Splatting with a dual-branch diffusion refiner) for nerfstudio."""

__version__ = "0.1.0"
