"""Control layer: controls, losses, solvers and checkpoints; usable from Python without Hydra."""

from .controls import CONTROL_MODES, ControlSchedule, apply_control

__all__ = ["CONTROL_MODES", "ControlSchedule", "apply_control"]
