# Table I. CPU default: kinematic mode, 16 randomised scenarios. On a GPU:
#   python experiments/compare.py n_random=1000 mode=physics
defaults:
  - compare_schema
  - _self_

methods: [log_barrier_qp, cbf_qp, dawn_ik, collision_ik, unfiltered]
n_random: 16
seed: 0
mode: kinematic
control_dt: 0.025
physics_dt: 0.005
duration_s: 18.0
barrier: paper
points_per_obstacle: 32
ik_iters: 5
rerun: true

hydra:
  run:
    dir: outputs/compare/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
  job_logging:
    loggers:
      jax:
        level: WARNING
