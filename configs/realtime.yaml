# The exported controller drives C MuJoCo through the paper scenario in wall-clock time:
#   python experiments/realtime.py [bundle=outputs/bundle] [rates=[40,1000]]
bundle: outputs/bundle
rates: [40, 1000]          # control rates [Hz]; the bundle's per-period bounds are rescaled
duration_s: 18.0           # scenario time per rate [s]
candidates: bundle         # env network points per link: the bundle's (an int c, or null: every point)
points_per_obstacle: 128
seed: 0
rerun: true                # one .rrd per rate (needs rerun-sdk)
progress: true
process:                   # gms_jax.realtime.process.configure_process, before the loops
  core: null               # pin to a core: first, a core number, or null (leave the affinity)
  keep_memory: true        # glibc keeps what a step frees (no page faults in the steps)
  lock_memory: false       # mlockall (needs CAP_IPC_LOCK or RLIMIT_MEMLOCK)

hydra:
  run:
    dir: outputs/realtime/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
