# A shape drawn as an image, fit into the box `size` (aspect kept): pass e.g. scene.body.path=/path/to/picture.png
defaults:
  - /schema/shape/image@_here_
  - _self_
_target_: mpmtorch.shapes.images.image_shape
shape: image
path: ???
center: [0.5, 0.5]
size: [0.5, 0.5]
threshold: 0.5
invert: false
