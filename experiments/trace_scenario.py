"""Replays one randomised scenario of a Table I run: why did it collide?

    python experiments/trace_scenario.py 142 'methods=[log_barrier_qp]' distance=both \
        env_checkpoint=<env> self_checkpoint=<self> n_random=1000 paper_form=false

The index and every override are those of the `compare.py` run (n_random and seed fix the
scenarios; Table I lists its colliding scenarios by index). Each method (and distance model) of
the configuration runs on that scenario with per-step records; written to `--out` (default
outputs/trace/<index>): `replay.json` (per method: Table I's metrics, the first contact, the
exact distance to the obstacles and to the nearest perceived point there: the perception gap)
and `replay.png` (both distances and the controller's nearest env row over time, per arm).
Prints the JSON.
"""

import argparse
import json
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_dir

from gms_jax import xla_cache
from gms_jax.config import CompareConfig, from_hydra, register_configs
from gms_jax.constants import PROJECT_ROOT
from gms_jax.control import QPParams
from gms_jax.provenance import atomic_write_text, git_revision
from gms_jax.sim.replay import replay
from gms_jax.viz import replay_figure


def main():
    xla_cache.enable()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("index", type=int, help="the randomised scenario's index in Table I")
    parser.add_argument("overrides", nargs="*", help="compare.py overrides of that run")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    register_configs()
    with initialize_config_dir(str(PROJECT_ROOT / "configs"), version_base="1.3"):
        cfg = from_hydra(CompareConfig, compose("compare", args.overrides))
    out_dir = args.out or Path("outputs/trace") / str(args.index)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs, forced = replay(cfg, args.index)
    result = {
        "index": args.index, "overrides": args.overrides, "forced_contact": forced,
        "git_revision": git_revision(),
        "methods": {name: {**r.contact(),
                           **{k: float(np.asarray(v)) for k, v in r.metrics.items()
                              if np.ndim(v) == 0 and k not in ("first_contact",)}}
                    for name, r in runs.items()},
    }  # fmt: skip
    atomic_write_text(out_dir / "replay.json", json.dumps(result, indent=2))
    title = f"randomised scenario {args.index}" + (" (contact forced)" if forced else "")
    replay_figure(out_dir / "replay.png", runs, float(QPParams.create().lambda_env), title)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
