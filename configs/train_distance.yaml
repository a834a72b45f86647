# python experiments/train_distance.py net=env        (CPU default: train=cpu)
# python experiments/train_distance.py net=self train=gpu
defaults:
  - net: env
  - train: cpu
  - _self_

seed: 0
eval_seed: 1000           # held-out test set (generated once, stored with its hash)
testset_dir: outputs/testsets
resume: null              # a checkpoint directory to continue
progress: true

hydra:
  run:
    dir: outputs/distance/${net.kind}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
  job_logging:
    loggers:
      jax:
        level: WARNING
