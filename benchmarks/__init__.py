"""Benchmarks of quadtk (run as modules: ``python -m benchmarks.bench_mixture``)."""
