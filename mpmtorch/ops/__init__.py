"""Ops layer: extension loading, the public op wrappers (validation, autograd, backend choice), the pure-torch twins.

``mpmtorch.ops.functions`` holds the wrappers of ``torch.ops.mpmtorch.*``; ``mpmtorch.ops.reference`` their twins
with the same signatures; ``mpmtorch.ops.stencil`` the B-spline stencil facts both share.
"""

from .functions import BACKENDS, g2p, kirchhoff_stress, p2g, p2g_mass, substep

__all__ = ["BACKENDS", "g2p", "kirchhoff_stress", "p2g", "p2g_mass", "substep"]
