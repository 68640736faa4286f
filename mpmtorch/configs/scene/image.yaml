# A body drawn as an image: pass scene.body.path=/path/to/picture.png
defaults:
  - /shape@body: image
  - _self_
body:
  center: [0.5, 0.5]
  size: [0.5, 0.5]
ppc: 4
