"""mpmtorch: a differentiable Material Point Method (MLS-MPM) for PyTorch.

Importing loads the compiled extension (``mpmtorch._C``). If it is missing, the import fails with the command that
builds it, unless ``MPMTORCH_BACKEND=reference`` is set, which selects the pure-torch ops explicitly.
"""

from .ops import extension as _extension

if _extension.load():
    from .ops import batching as _batching
    from .ops import functions as _ops

    _ops.register()
    _batching.register()

from .control import (  # noqa: E402
    CONTROL_MODES,
    Control,
    ControlModule,
    ControlSchedule,
    Controls,
    FControl,
    MaterialControl,
    apply_control,
)
from .physics.grid import Grid, Wall, Walls  # noqa: E402
from .physics.materials import (  # noqa: E402
    FixedCorotated,
    Fluid,
    Material,
    NeoHookean,
    Snow,
    TorchStress,
    lame_parameters,
)
from .ops.functions import (  # noqa: E402
    BACKENDS,
    g2p,
    kirchhoff_stress,
    p2g,
    p2g_mass,
    rollout_elastic,
    substep,
    substep_elastic,
)
from .physics.particles import Particles, State  # noqa: E402
from .physics.simulator import Body, Rollout, Simulator  # noqa: E402
from .physics.batched import BatchedRollout, BatchedScenes  # noqa: E402
from .physics.stability import NonFiniteError, OutOfDomainError, SimulationError, StabilityWarning, cfl_dt  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "BACKENDS", "BatchedRollout", "BatchedScenes", "CONTROL_MODES", "Body", "Control", "ControlModule",
    "ControlSchedule", "Controls", "FControl", "FixedCorotated",
    "Fluid", "Grid", "Material", "MaterialControl", "NeoHookean", "NonFiniteError", "OutOfDomainError", "Particles",
    "Rollout", "SimulationError", "Simulator", "Snow", "StabilityWarning", "State", "TorchStress", "Wall", "Walls",
    "apply_control", "cfl_dt", "g2p", "kirchhoff_stress", "lame_parameters", "p2g", "p2g_mass", "rollout_elastic",
    "substep", "substep_elastic",
]
