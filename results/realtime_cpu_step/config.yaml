bundle: outputs/bundle
rates:
- 40
- 1000
duration_s: 18.0
candidates: bundle
points_per_obstacle: 128
seed: 0
rerun: true
progress: false
process:
  core: null
  keep_memory: true
  lock_memory: false
