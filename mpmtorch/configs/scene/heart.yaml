defaults:
  - /shape@body: heart
  - _self_
body:
  center: [0.5, 0.5]
  size: [0.45, 0.45]
ppc: 4
