# The target region's shape is an option of the `shape` group (pick another with shape@target.region=star).
defaults:
  - /shape@region: disk
  - _self_
region:
  center: [0.5, 0.5]
  size: [0.45, 0.45]
