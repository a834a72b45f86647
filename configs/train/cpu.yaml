# @package _global_
# CPU default: a small network in a few minutes (accuracy stated in docs/results.md).
net:
  hidden: [128, 128, 128]
train:
  env: {steps: 3000, batch: 8, lr: 3.0e-3, eval_every: 250, checkpoint_every: 1000, val_size: 16,
        grad_weight: 0.0}
  self: {steps: 3000, batch: 1024, lr: 3.0e-3, eval_every: 250, checkpoint_every: 1000, val_size: 2048,
         grad_weight: 0.0}
eval_size: {env: 48, self: 20000}
