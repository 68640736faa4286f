defaults:
  - /shape@region: holes
  - _self_
region:
  holes: 2
  center: [0.5, 0.5]
  size: [0.7, 0.7]
