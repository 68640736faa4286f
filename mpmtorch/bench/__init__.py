"""Benchmarks: op benchmark (``python -m mpmtorch.bench``), step benchmark (``python -m mpmtorch.bench.step``)."""
