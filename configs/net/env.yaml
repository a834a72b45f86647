# EnvDistanceNet: one arm's 7 joints + a point in its base frame -> 9 per-link distances.
kind: env
hidden: [256, 256, 256, 256]   # the paper's 4 x 256
activation: silu               # smooth gradients for the QP (relu / leaky_relu available)
features: kinematic            # [x, sin q, cos q] + the point in the 9 link frames by the arm's forward
                               # kinematics (gms_jax/distance/kinematic.py); sincos: the paper's inputs
                               # [x, sin q, cos q] and the point (FACTS 8)
capsule_heads: true            # one head per capsule (12), each link the minimum of its heads
                               # (follows the crease where a two-capsule link's capsules meet):
                               # full size, held-out MAE 1.20 vs 1.57 mm and band gradient cosine
                               # 0.983 vs 0.956 without (results/train_distance_gpu.json,
                               # env_capsule_heads); false: one output per link (the CPU
                               # profile's choice, configs/train/cpu.yaml)
