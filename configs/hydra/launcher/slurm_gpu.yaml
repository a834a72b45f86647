# Sweep shards as Slurm jobs, one GPU each (hydra-submitit-launcher):
#   python experiments/sweep.py -m sweep=paper4 out=<shared dir> shard=0/4,1/4,2/4,3/4 \
#     hydra/launcher=slurm_gpu hydra.launcher.partition=<partition>
# Any submitit_slurm field can be overridden the same way (account, qos, constraint, ...).
defaults:
  - submitit_slurm

timeout_min: 60
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 16
mem_gb: 64
