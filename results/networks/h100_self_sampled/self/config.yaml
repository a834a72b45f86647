net:
  kind: self
  hidden: ${arch.${net.kind}.hidden}
  activation: silu
  features: kinematic
  pair_heads: true
  pairwise: ${oc.select:arch.${net.kind}.pairwise,false}
  capsule_heads: ${oc.select:arch.${net.kind}.capsule_heads,false}
arch:
  env:
    hidden:
    - 256
    - 256
    - 256
    - 256
    capsule_heads: true
  self:
    hidden:
    - 128
    - 128
    - 128
    pairwise: true
train:
  env:
    steps: 1000000
    batch: 64
    lr: 0.001
    warmup: 500
    eval_every: 2000
    checkpoint_every: 10000
    val_size: 64
    time_budget_s: 520
    grad_weight: 0.0
    data_reuse: 1
  self:
    steps: 1000000
    batch: 8192
    lr: 0.002
    warmup: 500
    eval_every: 2000
    checkpoint_every: 10000
    val_size: 20000
    time_budget_s: 485
    grad_weight: 0.0
    data_reuse: 4
    nearest_weight: 1024.0
    pairs_nearest: 16
    pairs_random: 16
eval_size:
  env: 256
  self: 100000
seed: 0
eval_seed: 1000
testset_dir: outputs/testsets
resume: null
progress: false
