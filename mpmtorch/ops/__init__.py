"""Ops layer: extension loading, the public op wrappers (validation, autograd, backend choice), the pure-torch twins.

``mpmtorch.ops.functions`` holds the wrappers of ``torch.ops.mpmtorch.*``; ``mpmtorch.ops.reference`` their twins
with the same signatures; ``mpmtorch.ops.stencil`` the B-spline stencil facts both share; ``mpmtorch.ops.params``
the op's non-tensor argument groups (``SubstepParams``); ``mpmtorch.ops.errors`` the typed errors of the ops.
"""

from .errors import NonFiniteInputError, NonFiniteOutputError, OpError, OutOfGridError
from .functions import (BACKENDS, g2p, kirchhoff_stress, p2g, p2g_mass, rollout_elastic, rollout_elastic_with,
                        substep, substep_elastic, substep_elastic_with, substep_with)
from .params import GridSpec, GridUpdate, SubstepParams

__all__ = ["BACKENDS", "GridSpec", "GridUpdate", "NonFiniteInputError", "NonFiniteOutputError", "OpError",
           "OutOfGridError", "SubstepParams", "g2p", "kirchhoff_stress", "p2g", "p2g_mass", "rollout_elastic",
           "rollout_elastic_with", "substep", "substep_elastic", "substep_elastic_with", "substep_with"]
