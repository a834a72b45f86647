# SelfDistanceNet: 14 joints -> minimum arm-arm distance.
kind: self
hidden: [256, 256, 256, 256]
activation: silu
features: sincos
