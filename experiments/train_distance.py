"""Trains a distance network from the exact geometry, then evaluates it on the held-out set.

    python experiments/train_distance.py net=env              # CPU default (small model)
    python experiments/train_distance.py net=self
    python experiments/train_distance.py net=env train=gpu    # full 4 x 256 model on a GPU
    python experiments/train_distance.py net=env resume=outputs/distance/env/<run>

Writes the checkpoint (manifest.json, params.safetensors, opt_state.safetensors), train.json
(loss history, label histogram, wall time), eval.json / eval.md and error_vs_distance.png to
the run directory (or the resumed one).
"""

import json
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from gms_jax import xla_cache
from gms_jax.config import config_errors
from gms_jax.distance.evaluate import evaluate_checkpoint
from gms_jax.distance.nets import NetConfig
from gms_jax.distance.train import TrainConfig, train
from gms_jax.provenance import atomic_write_text
from gms_jax.robot import load_dual_arm


def build(cfg):
    """(NetConfig, TrainConfig, eval size) from the hydra config, with clear errors."""
    data = OmegaConf.to_container(cfg, resolve=True)
    with config_errors():
        net = NetConfig(**data["net"])
    with config_errors(f"train.{net.kind}"):
        train_cfg = TrainConfig(**{"seed": data["seed"], **data["train"][net.kind]})
    return net, train_cfg, int(data["eval_size"][net.kind])


@hydra.main(config_path="../configs", config_name="train_distance", version_base="1.3")
def main(cfg) -> None:
    xla_cache.enable()
    net, train_cfg, eval_size = build(cfg)
    out_dir = Path(cfg.resume) if cfg.resume else Path(HydraConfig.get().runtime.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    robot = load_dual_arm()
    record = train(net, train_cfg, robot, out_dir, resume=bool(cfg.resume),
                   progress=cfg.progress)  # fmt: skip
    atomic_write_text(out_dir / "train.json", json.dumps(record, indent=2, default=float))
    ev = evaluate_checkpoint(out_dir, robot, eval_size, cfg.eval_seed, Path(cfg.testset_dir),
                             extra={"train_time_s": round(record["train_time_s"], 1)})  # fmt: skip
    print((out_dir / "eval.md").read_text())
    print(json.dumps({"checkpoint": str(out_dir), "train_time_s": record["train_time_s"],
                      **{k: ev["metrics"][k] for k in ("mae", "band_mae", "grad_cosine_band",
                                                       "false_safe_rate")}}))  # fmt: skip


if __name__ == "__main__":
    main()
