# CPU default: 2 x 2 grid over lambda and alpha x 2 randomised scenarios, 3 s rollouts.
design: grid
axes:
  - {name: lambda_env, values: [0.06, 0.1]}
  - {name: alpha, values: [1.0, 5.0]}
scenario: randomized
seeds: 2
duration_s: 3.0
points_per_obstacle: 32
