# CPU default: 2 x 2 grid over lambda and alpha x 2 randomised scenarios, 3 s rollouts.
design: grid
axes:
  - {name: lambda_env, values: [0.06, 0.1]}
  - {name: alpha, values: [1.0, 5.0]}
scenario: randomized
seeds: 2
duration_s: 3.0
points_per_obstacle: 32

# Controller and rollout (shape-changing: vary them with hydra -m, not as axes)
method: log_barrier_qp
mode: kinematic
barrier: log
env_rows: 4
self_rows: 4
control_dt: 0.025
ik_iters: 5
noise_std: 0.0
dropout: 0.0
seed0: 0
chunk_size: null
fixed: {}
