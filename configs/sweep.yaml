# python experiments/sweep.py                      (CPU default: sweep=cpu)
# python experiments/sweep.py sweep=paper4         (10,000 rollouts on a GPU)
# Shape-changing choices are hydra multirun axes, e.g.
#   python experiments/sweep.py -m sweep.method=log_barrier_qp,cbf_qp sweep.mode=kinematic,physics
defaults:
  - sweep: cpu
  - _self_

out: null          # a sweep directory to resume (default: the hydra run directory)
progress: true

hydra:
  run:
    dir: outputs/sweep/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/sweep/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  job_logging:
    loggers:
      jax:
        level: WARNING
