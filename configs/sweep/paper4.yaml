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
