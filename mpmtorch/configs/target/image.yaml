# A target drawn as an image: pass target.region.path=/path/to/picture.png
defaults:
  - /shape@region: image
  - _self_
region:
  center: [0.5, 0.5]
  size: [0.6, 0.6]
