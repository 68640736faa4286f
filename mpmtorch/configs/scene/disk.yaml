# A disk (the body's shape is an option of the `shape` group: pick another with shape@scene.body=star).
defaults:
  - /shape@body: disk
  - _self_
body:
  center: [0.5, 0.5]
  size: [0.4, 0.4]
ppc: 4
