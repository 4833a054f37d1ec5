"""Kernel microbenchmarks of plgslam's ops versus pure torch (run ``python -m benchmarks``).

One module per op (bench_triplane, bench_raysample, bench_composite, bench_smoothness), each
with ``run(settings) -> rows`` and its input builders; :mod:`benchmarks.harness` times them.
"""
import plgslam  # noqa: F401  before torch: its OpenMP workers wait passively, as in `plgslam run`
