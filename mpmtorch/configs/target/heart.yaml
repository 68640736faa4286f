defaults:
  - /shape@region: heart
  - _self_
region:
  center: [0.5, 0.5]
  size: [0.45, 0.45]
