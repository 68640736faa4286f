"""Peer benchmark: mpmtorch against NVIDIA Warp and Taichi on one differentiable MLS-MPM problem
(``mpmtorch-bench-peers`` or ``python3 -m mpmtorch.bench.peers``; see :mod:`mpmtorch.bench.peers.driver`).

problem.py states the problem once (and runs mpmtorch's side of it), warp_peer.py and taichi_peer.py write it as
those libraries' users do, driver.py checks agreement in float64 and times all three. Warp and Taichi are optional
(``pip install 'mpmtorch[peers]'``) and imported only when a runner is built.
"""

from .driver import main, run

__all__ = ["main", "run"]
