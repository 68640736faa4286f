defaults:
  - /shape@region: star
  - _self_
region:
  center: [0.5, 0.5]
  size: [0.6, 0.6]
