# SelfDistanceNet: 14 joints -> minimum arm-arm distance.
kind: self
hidden: [256, 256, 256, 256]
activation: silu
features: kinematic            # [x, sin q, cos q] + the 576 distances between the arms' capsule
                               # endpoints (forward kinematics); sincos: the paper's [x, sin q, cos q]
pair_heads: true               # true: one output per capsule pair (12 x 12), d_self their minimum
pairwise: false                # true: `hidden` is one MLP shared by the 144 pairs, each on its own
                               # four endpoint distances and a learned pair embedding (nets.py)
