# SelfDistanceNet: 14 joints -> minimum arm-arm distance.
kind: self
hidden: [256, 256, 256, 256]
activation: silu
features: sincos               # kinematic: + distances between the arms' 48 capsule endpoints (FK)
pair_heads: true               # true: one output per capsule pair (12 x 12), d_self their minimum
