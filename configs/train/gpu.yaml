# @package _global_
# Full models (env 4 x 256, self pairwise 3 x 128) on one GPU. Each run is time-boxed: after
# 200 timed steps its length is fixed to what fits time_budget_s (compile included), refitted
# at every evaluation to the rate since the last one (shorter when another job takes part of
# the card, longer when the rate has climbed), and the cosine schedule ends there. 520 s each: one network alone on the card, within
# the 10-minute goal and one device call (results/train_distance_gpu.json).
# The architecture per network kind (`net.kind` picks its entry; `net.hidden=...` etc. on the
# command line still win).
arch:
  env: {hidden: [256, 256, 256, 256], capsule_heads: true}
  # self: pairwise (one MLP shared by the capsule pairs, 3 x 128) with nearest_weight 1,024 and
  # 16 + 16 sampled pairs per sample (below), alone on one NVIDIA H100 for 485 s: 230,035 steps,
  # 0.44 mm, band cosine 0.987, false-safe 0 (results/networks/h100_self_sampled/self), against
  # every pair's 30,944 steps, 1.57 mm, 0.960 (results/networks/h100_self_alone/self) and the
  # 4 x 256 one MLP's 4.36 mm, 0.888 in 591 s (results/networks/h100_kinematic/self)
  self: {hidden: [128, 128, 128], pairwise: true}
net:
  hidden: ${arch.${net.kind}.hidden}
  capsule_heads: ${oc.select:arch.${net.kind}.capsule_heads,false}
  pairwise: ${oc.select:arch.${net.kind}.pairwise,false}
train:
  env: {steps: 1000000, batch: 64, lr: 1.0e-3, warmup: 500, eval_every: 2000,
        checkpoint_every: 10000, val_size: 64, time_budget_s: 520,
        grad_weight: 0.0, data_reuse: 1}
  # data_reuse 4: each label serves 4 steps; beside fresh batches on one NVIDIA H200 (200 s
  # each, the card shared): 115,512 vs 79,443 steps, MAE 5.87 vs 6.37 mm, band cosine 0.858 vs
  # 0.849, false-safe 0.028 vs 0.048 % (results/train_distance_gpu.json, ab_self_data_reuse)
  # lr 2e-3: three arms at once on one NVIDIA H200 (400 s each, ~170,000 steps): MAE 4.34 vs
  # 5.17 mm, band cosine 0.887 vs 0.871, false-safe 0.005 vs 0.023 % at lr 1e-3 (5e-4: 6.33 mm,
  # 0.855; results/train_distance_gpu.json, ab_self_lr_width and ab_self_reuse_batch)
  self: {steps: 1000000, batch: 8192, lr: 2.0e-3, warmup: 500, eval_every: 2000,
         checkpoint_every: 10000, val_size: 20000, time_budget_s: 520,
         grad_weight: 0.0, data_reuse: 4,
         nearest_weight: 1024.0,  # as the CPU profile (configs/train/cpu.yaml)
         # each sample's 16 nearest pairs and 16 of the other 128 at random (weighted 8): 7.4x
         # the steps of all 144 in the same 485 s on one H100 (docs/results.md)
         pairs_nearest: 16, pairs_random: 16}
eval_size: {env: 256, self: 100000}
