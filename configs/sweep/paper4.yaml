# The paper's four parameters on a grid (625 sets) x 16 paper-scenario seeds: 10,000 rollouts.
# GPU-sized:  python experiments/sweep.py sweep=paper4
design: grid
axes:
  - {name: lambda_env, low: 0.03, high: 0.15, num: 5}
  - {name: mu_self, low: 0.03, high: 0.15, num: 5}
  - {name: alpha, low: 0.5, high: 20.0, num: 5, log: true}
  - {name: beta, low: 0.1, high: 10.0, num: 5, log: true}
scenario: paper
seeds: 16
noise_std: 0.002       # cloud noise [m]: the seeds of the paper scenario differ in perception

# Controller and rollout (shape-changing: vary them with hydra -m, not as axes)
method: log_barrier_qp
mode: kinematic
barrier: log
env_rows: 3
self_rows: 4
control_dt: 0.025
duration_s: 18.0
points_per_obstacle: 128
ik_iters: 5
dropout: 0.0
seed0: 0
chunk_size: null
fixed: {}
