"""Table I: the paper's QP and its baselines on the `paper` scenario and N randomised ones.

    python experiments/compare.py                              # CPU default (small N)
    python experiments/compare.py n_random=1000 rerun=false    # on a GPU
    python experiments/compare.py ... hydra.run.dir=outputs/compare/<run>   # resume a run

Writes `table.md`, `table.csv`, `summary.json`, the distance and trajectory figures and one
rerun recording per method (when rerun-sdk is installed) to the hydra run directory. Each
method's results are saved under `methods/` when it finishes, so a run stopped by a time limit
resumes where it stopped when started again with the same configuration and directory.
"""

import json
from pathlib import Path

import hydra
import jax
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from gms_jax import xla_cache
from gms_jax.config import CompareConfig, from_hydra, register_configs
from gms_jax.sim.compare import run_compare

register_configs()


@hydra.main(config_path="../configs", config_name="compare", version_base="1.3")
def main(cfg) -> None:
    xla_cache.enable()
    config = from_hydra(CompareConfig, cfg)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    result = run_compare(config, out_dir)
    print((out_dir / "table.md").read_text())
    print(json.dumps({"out_dir": str(out_dir), "device": jax.devices()[0].device_kind,
                      "paper_qp_collision_free": result["paper_qp_collision_free"]}))  # fmt: skip


if __name__ == "__main__":
    main()
