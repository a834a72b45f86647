"""Runs (or resumes) a parameter sweep: one jitted, vmapped, sharded function over
(parameter set x scenario seed), chunk by chunk (`gms_jax.sweep.run`).

    python experiments/sweep.py                          # CPU default (configs/sweep/cpu.yaml)
    python experiments/sweep.py sweep=paper4             # 625 sets x 16 seeds on a GPU
    python experiments/sweep.py sweep=paper4 out=outputs/sweep/<run>   # resume a sweep
    python experiments/sweep.py -m sweep=paper4 out=/shared/paper4 shard=0/4,1/4,2/4,3/4 \
        hydra/launcher=slurm_gpu hydra.launcher.partition=<p>
                                       # 4 Slurm jobs share one sweep (submitit_local: here)

Writes manifest.json, chunks/, results.csv and aggregate.csv; then the analysis
(`experiments/analyze_sweep.py`: report.md with the figures) into the same directory.
"""

import json
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig

from gms_jax import xla_cache
from gms_jax.config import from_hydra
from gms_jax.sweep import SweepSpec, run_sweep
from gms_jax.sweep.analysis import analyze
from gms_jax.sweep.run import parse_shard


@hydra.main(config_path="../configs", config_name="sweep", version_base="1.3")
def main(cfg) -> None:
    xla_cache.enable()
    spec = from_hydra(SweepSpec, cfg.sweep)
    if cfg.shard is not None and not cfg.out:
        raise SystemExit("config error: shard: the shards of a sweep share one directory; "
                         "give out=<dir>")  # fmt: skip
    out_dir = Path(cfg.out) if cfg.out else Path(HydraConfig.get().runtime.output_dir)
    result = run_sweep(spec, out_dir, progress=cfg.progress, shard=parse_shard(cfg.shard))
    if result["complete"] and cfg.analyze:
        result["report"] = str(analyze(out_dir, progress=cfg.progress))
    print(json.dumps(result, indent=2, default=str))


if __name__ == "__main__":
    main()
