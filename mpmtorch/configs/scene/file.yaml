# A body read from a particle file (an npz written by mpmtorch, e.g. a run's final.npz):
#   mpmtorch-morph scene=file scene.body.path=outputs/morph/final.npz
defaults:
  - /shape@body: file
  - _self_
ppc: 4
