# Export trained weights and QP parameters to a bundle for the real-time controller:
#   python experiments/export.py checkpoint_env=D1 checkpoint_self=D2 [params=best_params.json]
checkpoint_env: ???      # a distance checkpoint directory (net=env)
checkpoint_self: ???     # a distance checkpoint directory (net=self)
params: null             # a QPParams file (a sweep's best_params.json); null: the paper's setting
out: outputs/bundle      # the bundle directory (overwritten file by file, manifest last)
export:                  # the controller the bundle describes (gms_jax.export.ExportConfig)
  method: log_barrier_qp
  barrier: log
  mode: linearized
  env_rows: 4
  self_rows: 4           # arm-arm rows: the 4 nearest capsule pairs of a pair-head network (1 otherwise)
  sqp_iters: 3
  solver_iters: 20
  control_period_s: 0.025
  ik_iters: 5
  ik_damping: 0.05
  ik_step_clip: 0.2
  ik_rot_weight: 1.0
  r_cap: 0.25
  robot_margin: 0.01
  candidates: 8          # env network on the 8 points nearest each link (null: every point)
  env_gate: auto         # and only for links nearer the cloud than 0.2 m + the env network's held-out
                         # max error (0.225 m for the bundle's network); a number [m], or null: every link
  self_margin: auto      # a pairwise self network only on the capsule pairs that could give a row if
                         # within its held-out max error of their distance; a number [m], or null: all
  net_dtype: float32     # network arithmetic of the real-time controller (float64: JAX's numbers)

hydra:
  run:
    dir: outputs/export/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
