# python experiments/sweep.py                      (CPU default: sweep=cpu)
# python experiments/sweep.py sweep=paper4         (10,000 rollouts on a GPU)
# Shape-changing choices are hydra multirun axes, e.g.
#   python experiments/sweep.py -m sweep.method=log_barrier_qp,cbf_qp sweep.mode=kinematic,physics
# On a Slurm cluster (hydra-submitit-launcher), n jobs share one sweep directory:
#   python experiments/sweep.py -m sweep=paper4 out=<dir> shard=0/4,1/4,2/4,3/4 \
#     hydra/launcher=slurm_gpu hydra.launcher.partition=<p>   (configs/hydra/launcher/)
defaults:
  - sweep: cpu
  - _self_

out: null          # a sweep directory to resume (default: the hydra run directory)
shard: null        # 'i/n': only chunks c with c % n == i (n jobs share `out`; see sweep.py)
analyze: true      # write report.md etc. when the sweep is complete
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
