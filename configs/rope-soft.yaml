# rope-reshape-v0 with a rope half as stiff: shapeservo run rope-reshape-v0 --config configs/rope-soft.yaml
object:
  stiffness_scale: 0.5
