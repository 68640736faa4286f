# A disk broken in two: its halves moved split_gap apart (two pieces, genus 0 -> two components).
defaults:
  - /shape@region: disk
  - _self_
region:
  center: [0.5, 0.5]
  size: [0.4, 0.4]
  split_gap: 0.2
