"""The exported controller at the real control rate: C MuJoCo, wall clock, the paper scenario.

    python experiments/realtime.py [bundle=outputs/bundle] [rates=[40,1000]] [duration_s=18]

For each rate: the per-period bounds of the bundle are rescaled to the rate (same rad/s), the
loop runs in wall-clock time (`gms_jax.sim.realtime_loop`), and deadline misses, late ticks,
step latencies and the rollout metrics (exact geometry) are written to `realtime.json` and
`realtime.md` in the run directory, with a latency histogram and one rerun recording per rate.
The process is set up first as `process` says (`gms_jax.realtime.process.configure_process`:
by default glibc keeps the memory a step frees, so that steps do not page-fault; `core` pins
it, `lock_memory` locks its pages), and what was done is recorded in realtime.json.
"""

import json
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from gms_jax import xla_cache
from gms_jax.config import config_errors
from gms_jax.realtime.bundle import read_bundle
from gms_jax.realtime.process import configure_process
from gms_jax.sim.realtime_loop import run_rates


@hydra.main(config_path="../configs", config_name="realtime", version_base="1.3")
def main(cfg) -> None:
    xla_cache.enable()
    with config_errors("bundle"):
        read_bundle(cfg.bundle)  # (validated before anything starts)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    setup = configure_process(cfg.process.core, bool(cfg.process.keep_memory),
                              bool(cfg.process.lock_memory))  # fmt: skip
    summary = run_rates(Path(cfg.bundle), list(cfg.rates), float(cfg.duration_s), cfg.candidates,
                        int(cfg.points_per_obstacle), int(cfg.seed), out_dir, bool(cfg.rerun),
                        bool(cfg.progress), process=setup.to_dict())  # fmt: skip
    print((out_dir / "realtime.md").read_text())
    print(
        json.dumps(
            {
                "out_dir": str(out_dir),
                **{f"misses_{r}hz": v["deadline_misses"] for r, v in summary["rates"].items()},
            }
        )
    )


if __name__ == "__main__":
    main()
