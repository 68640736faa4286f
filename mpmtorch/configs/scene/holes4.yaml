# A disk with four holes (genus 4); at size 0.7 its area equals that of holes2 and ring at size 0.7.
defaults:
  - /shape@body: holes
  - _self_
body:
  holes: 4
  center: [0.5, 0.5]
  size: [0.7, 0.7]
ppc: 4
