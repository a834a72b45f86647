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
tracking: interpolated   # physics mode: ramped reference + velocity feed-forward (FR3 interface)
barrier: log             # gms_jax rows; the paper's literal QP runs beside them (paper_form)
env_rows: 4              # rows per arm: the 4 capsules nearest the cloud (constants.ENV_ROWS)
self_rows: 4             # arm-arm rows: the 4 closest capsule pairs
paper_form: true         # also run log_barrier_qp[paper]: barrier paper, one row each
opposed_rows: false      # exact rows: also each env row's capsule's nearest point on its other side
points_per_obstacle: 128
ik_iters: 5
distance: exact          # exact | learned | both (learned needs the two checkpoints below)
env_checkpoint: null     # e.g. outputs/distance/env/<run>
self_checkpoint: null    # e.g. outputs/distance/self/<run>
rerun: true
chunk: null              # randomised rollouts per compiled call, each saved when done; null: all at once
                         # on a GPU, 64 on a CPU
randomized: {}            # randomized_scenario options: +randomized.obstacles=targets, +randomized.orbit_speed_range=[0.3,1.0]
params: {}                # QPParams overrides for every method: +params.alpha=1.0 +params.task_clip=0.0125
params_file: null         # a JSON of QPParams fields applied before params (a sweep's best_params.json)
settle_s: 2.0             # the paper table's second error column: the steps at t >= settle_s (after the approach)

hydra:
  run:
    dir: outputs/compare/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
  job_logging:
    loggers:
      jax:
        level: WARNING
