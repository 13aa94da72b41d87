"""GPU-machine helpers of dualdiff3d-ns, run as files from a checkout (the campaign, refiner latency, rasterizer
parity, the fern step-time comparison, device_*.sh) and their committed results; the sparse-view harness and its
report they drive ship in the package (dualdiff3d_ns.jobs.benchmarks)."""
