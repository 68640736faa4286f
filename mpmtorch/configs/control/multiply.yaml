# F controls at steps 0, stride, 2 stride, ... (mode multiply); the horizon and particle count come at run time.
_target_: mpmtorch.control.FControl.every
_partial_: true
mode: multiply
stride: 10
