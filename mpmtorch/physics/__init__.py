"""Physics layer: grid and walls, particles and states, materials, the simulator, stability guards."""

from .grid import Grid, Wall, Walls
from .materials import FixedCorotated, Fluid, Material, NeoHookean, Snow, TorchStress, lame_parameters
from .particles import Particles, State
from .simulator import Body, Rollout, Simulator, StepControl
from .batched import BatchedRollout, BatchedScenes
from .stability import NonFiniteError, OutOfDomainError, SimulationError, StabilityWarning, cfl_dt

__all__ = [
    "BatchedRollout", "BatchedScenes", "Body", "FixedCorotated",
    "Fluid", "Grid", "Material", "NeoHookean", "NonFiniteError", "OutOfDomainError",
    "Particles", "Rollout", "SimulationError", "Simulator", "Snow", "StabilityWarning", "State", "StepControl",
    "TorchStress", "Wall", "Walls", "cfl_dt", "lame_parameters",
]
