# F controls at steps 0, stride, 2 stride, ... (mode add); the horizon and particle count come at run time.
_target_: mpmtorch.control.FControl.every
_partial_: true
mode: add
stride: 10
