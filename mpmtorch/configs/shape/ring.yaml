# An annulus (genus 1): inner radius = inner_ratio x outer radius.
defaults:
  - /schema/shape/ring@_here_
  - _self_
_target_: mpmtorch.shapes.primitives.ring
shape: ring
center: [0.5, 0.5]
size: [0.5, 0.5]
inner_ratio: 0.5
