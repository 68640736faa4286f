"""Control layer: controls (one protocol for every kind), losses, solvers and checkpoints; usable without Hydra."""

from .controls import CONTROL_MODES, Control, ControlSchedule, Controls, FControl, apply_control
from .material_control import MaterialControl
from .mass_control import MassControl
from .module import ControlModule

__all__ = ["CONTROL_MODES", "Control", "ControlModule", "ControlSchedule", "Controls", "FControl", "MassControl",
           "MaterialControl", "apply_control"]
