# A disk with two holes (genus 2).
defaults:
  - /shape@body: holes
  - _self_
body:
  holes: 2
  center: [0.5, 0.5]
  size: [0.5, 0.5]
ppc: 4
