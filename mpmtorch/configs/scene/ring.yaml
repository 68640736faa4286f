# An annulus (genus 1); at this size and inner_ratio its area equals that of scene=holes4 (and holes2 at size 0.7).
defaults:
  - /shape@body: ring
  - _self_
body:
  center: [0.5, 0.5]
  size: [0.7, 0.7]
  inner_ratio: 0.42
ppc: 4
