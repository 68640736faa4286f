defaults:
  - /shape@region: ring
  - _self_
region:
  center: [0.5, 0.5]
  size: [0.5, 0.5]
