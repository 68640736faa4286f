# A solid torus (genus 1): the points within minor_radius of the circle of major_radius about `center`, in the plane
# normal to `axis` (3D; axis z: a ring standing up, its hole facing the front view).
defaults:
  - /schema/shape/torus@_here_
  - _self_
_target_: mpmtorch.shapes.solids.torus
shape: torus
center: [0.5, 0.5, 0.5]
major_radius: 0.2
minor_radius: 0.08
axis: z
