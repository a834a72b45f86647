# The paper's four parameters on a grid (625 sets) x 16 paper-scenario seeds: 10,000 rollouts.
# Every axis holds the paper's value (lambda = mu = 0.1, alpha = 5, beta = 1), so its setting is
# one of the swept sets. GPU-sized:  python experiments/sweep.py sweep=paper4
design: grid
axes:
  - {name: lambda_env, values: [0.03, 0.05, 0.075, 0.1, 0.15]}
  - {name: mu_self, values: [0.03, 0.05, 0.075, 0.1, 0.15]}
  - {name: alpha, values: [0.5, 1.5, 5.0, 10.0, 20.0]}
  - {name: beta, values: [0.1, 0.3, 1.0, 3.0, 10.0]}
scenario: paper
seeds: 16
noise_std: 0.002       # cloud noise [m]: the seeds of the paper scenario differ in perception

# Controller and rollout (shape-changing: vary them with hydra -m, not as axes)
method: log_barrier_qp
mode: kinematic
barrier: log
env_rows: 3              # as results/sweep_paper4 was run (the default is now 4: constants.ENV_ROWS)
self_rows: 4
control_dt: 0.025
duration_s: 18.0
points_per_obstacle: 128
ik_iters: 5
dropout: 0.0
seed0: 0
chunk_size: null
fixed: {}
