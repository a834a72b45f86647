# The main job. `python experiments/pipeline.py` runs every stage on the CPU default;
# `profile=gpu` (later stages) scales the same stages up.
defaults:
  - pipeline_schema
  - robot: dual_fr3
  - _self_

seed: 0
profile: cpu
geometry:
  n_random: 256
  n_points: 512
  sphere_points: 64
filter:
  obstacle_below_tcp: 0.10
  n_points: 64
  n_steps: 25
  recover_within: 10
distance:
  hidden: [64, 64]
  features: kinematic # forward-kinematics features (docs/results.md); sincos: the paper's inputs
  pair_heads: true     # the self network: one output per capsule pair (configs/net/self.yaml)
  capsule_heads: false # the env network: per-link outputs, as the CPU profile (configs/train/cpu.yaml)
  pairwise: true       # the self network one MLP shared by the capsule pairs (configs/net/self.yaml):
                       # here held-out MAE 14.3 vs 24.9 mm, cosine 0.783 vs 0.689 (docs/results.md)
  steps: 600
  env_batch: 4
  self_batch: 256
  eval_env: 16
  eval_self: 5000
  self_data_reuse: 4  # each self label serves 4 steps (results/data_reuse_cpu.json)
  self_nearest_weight: 1024.0  # the pairs near each sample's minimum weigh more (configs/train/cpu.yaml):
                               # here MAE 14.15 vs 14.30 mm, cosine 0.789 vs 0.783, false-safe 0.48 vs 0.82 %
sweep:
  held_out: 4
  spec:
    design: grid
    axes:
      - {name: lambda_env, values: [0.06, 0.1]}
      - {name: alpha, values: [1.0, 5.0]}
    scenario: randomized
    seeds: 2
    duration_s: 3.0
    points_per_obstacle: 32
export:               # bundle of the distance networks + the sweep's best set, real-time loop
  duration_s: 6.0     # 40 Hz, C MuJoCo, wall clock
  fast_rate_hz: 1000.0
  fast_duration_s: 1.0
  candidates: bundle      # the bundle's env-network points per link
compare:
  methods: [log_barrier_qp, cbf_qp, dawn_ik, collision_ik, unfiltered]
  n_random: 2
  mode: kinematic
  duration_s: 18.0
  rerun: false

hydra:
  run:
    dir: outputs/pipeline/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
  job_logging:
    loggers:
      jax:
        level: WARNING
