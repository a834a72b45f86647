"""The main job: every capability's stage, end to end, on the CPU default.

python experiments/pipeline.py                 # CPU default
python experiments/pipeline.py geometry.n_random=4096 robot.dtype=float64
"""

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from gms_jax import xla_cache
from gms_jax.config import PipelineConfig, from_hydra, register_configs
from gms_jax.pipeline import run_pipeline

register_configs()


@hydra.main(config_path="../configs", config_name="pipeline", version_base="1.3")
def main(cfg) -> None:
    xla_cache.enable()
    config = from_hydra(PipelineConfig, cfg)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    results = run_pipeline(config, out_dir)
    if not all(r.ok for r in results):
        sys.exit(1)


if __name__ == "__main__":
    main()
