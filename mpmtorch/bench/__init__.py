"""Benchmarks: op benchmark (``mpmtorch-bench``, ``python -m mpmtorch.bench``), step benchmark
(``python -m mpmtorch.bench.step``), peer benchmark against Warp and Taichi (``mpmtorch-bench-peers``,
``python -m mpmtorch.bench.peers``), and what they and the study scripts share: the meters (``meters``: saved bytes,
wall / CPU time), the disk scene (``scenes``) and the machine description (``machine``)."""
