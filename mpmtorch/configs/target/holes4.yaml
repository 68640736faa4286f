defaults:
  - /shape@region: holes
  - _self_
region:
  holes: 4
  center: [0.5, 0.5]
  size: [0.5, 0.5]
