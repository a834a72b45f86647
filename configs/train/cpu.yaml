# @package _global_
# CPU default: a small network in a few minutes (accuracy stated in docs/results.md).
# The architecture per network kind (`net.kind` picks its entry; `net.hidden=...` etc. on the
# command line still win).
arch:
  # capsule heads pay at full size, not at this one (3,000 steps, seed 0, same held-out set):
  # MAE 18.4 vs 17.1 mm, false-safe 0.26 vs 0.17 %, band cosine 0.672 vs 0.640 (docs/results.md)
  env: {hidden: [128, 128, 128], capsule_heads: false}
  # pairwise 3 x 64 (batch 256) beside 3 x 128 one MLP (batch 1,024), 3,000 steps, seed 0:
  # MAE 6.54 vs 15.08 mm, band cosine 0.875 vs 0.740, false-safe 0.071 vs 0.85 %
  # (results/self_pairwise_cpu.json)
  self: {hidden: [64, 64, 64], pairwise: true}
net:
  hidden: ${arch.${net.kind}.hidden}
  capsule_heads: ${oc.select:arch.${net.kind}.capsule_heads,false}
  pairwise: ${oc.select:arch.${net.kind}.pairwise,false}
train:
  env: {steps: 3000, batch: 8, lr: 3.0e-3, eval_every: 250, checkpoint_every: 1000, val_size: 16,
        grad_weight: 0.0, data_reuse: 1}
  # data_reuse 4: each label serves 4 steps (labels are ~80 % of a self step here): the same
  # accuracy in 122 s instead of 323 s (results/data_reuse_cpu.json)
  # nearest_weight: the pairs within 2 cm of each sample's minimum weigh this much more (no step
  # cost). 1,024 beside 64 on the pairwise network, seeds 0 / 1: MAE 5.59 / 6.83 vs 6.54 / 8.51
  # mm, band cosine 0.890 / 0.877 vs 0.875 / 0.856, false-safe 0.031 / 0.024 vs 0.071 / 0.165 %
  # (4,096: no better; results/self_nearest_weight_pairwise_cpu.json). On the one MLP 64 beside
  # 0 (results/self_nearest_weight_cpu.json): 15.08 vs 16.01 mm.
  # pairs_nearest / pairs_random: each sample's loss on its 16 nearest pairs and 16 of the other
  # 128 (weighted 8): 3,000 steps in 54 s (5.61 mm, band cosine 0.891, false-safe 0.031 %), all
  # 144 pairs ~250 s for the same figures (5.59 mm, 0.890, 0.031 %); so 6,000 steps in 109 s:
  # 4.57 mm, 0.909, 0.016 % (results/self_pairs_sampled_cpu.json)
  self: {steps: 6000, batch: 256, lr: 3.0e-3, eval_every: 250, checkpoint_every: 1000, val_size: 2048,
         grad_weight: 0.0, data_reuse: 4, nearest_weight: 1024.0,
         pairs_nearest: 16, pairs_random: 16}
eval_size: {env: 48, self: 20000}
