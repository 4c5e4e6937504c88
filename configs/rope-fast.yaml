# a quick rope-reshape-v0 for trying things out: smaller images, shorter settling and exploration
camera:
  width: 320
  height: 240
start_settle_s: 2.0
goal:
  settle_s: 2.0
loop:
  explore_samples: 20
  min_time_s: 6.0
