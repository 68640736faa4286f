"""Peer benchmark: mpmtorch against NVIDIA Warp and Taichi on one differentiable MLS-MPM problem
(``mpmtorch-bench-peers`` or ``python3 -m mpmtorch.bench.peers``; see :mod:`mpmtorch.bench.peers.driver`).

problem.py states the problem once, in 2D (a disk) and 3D (a ball), and runs mpmtorch's side of it; warp_peer.py
(2D) with warp_peer3d.py (3D kernels) and taichi_peer.py (both dimensions) write it as those libraries' users do;
driver.py checks agreement in float64 and times all three (``--dim 2|3``). Warp and Taichi are optional
(``pip install 'mpmtorch[peers]'``) and imported only when a runner is built.
"""

from .driver import main, run

__all__ = ["main", "run"]
