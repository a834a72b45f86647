"""Exports two distance checkpoints and a QPParams file to a real-time bundle.

    python experiments/export.py checkpoint_env=outputs/distance/env/<run> \
        checkpoint_self=outputs/distance/self/<run> [params=<sweep>/best_params.json] [out=DIR]

Writes the bundle (manifest.json, env/self .safetensors and .onnx) to `out`, checks that it
loads in the numpy controller, and prints one JSON line (files, ONNX-vs-Flax error).
"""

import json
from pathlib import Path

import hydra

from gms_jax import xla_cache
from gms_jax.config import from_hydra
from gms_jax.export import ExportConfig, export_bundle, load_params
from gms_jax.realtime import Controller


@hydra.main(config_path="../configs", config_name="export", version_base="1.3")
def main(cfg) -> None:
    xla_cache.enable()
    params = load_params(Path(cfg.params) if cfg.params else None)
    export_cfg = from_hydra(ExportConfig, cfg.export)
    source = {"checkpoint_env": str(cfg.checkpoint_env),
              "checkpoint_self": str(cfg.checkpoint_self), "params": cfg.params}  # fmt: skip
    manifest = export_bundle(Path(cfg.out), Path(cfg.checkpoint_env),
                             Path(cfg.checkpoint_self), params, export_cfg, source)  # fmt: skip
    Controller.from_bundle(manifest.parent)  # the bundle validates and loads without JAX
    m = json.loads(manifest.read_text())
    parity = {k: v["onnx_max_abs_diff_vs_flax"] for k, v in m["networks"].items()}
    print(json.dumps({"bundle": str(manifest.parent), "files": m["files"],
                      "onnx_max_abs_diff_vs_flax": parity}))  # fmt: skip


if __name__ == "__main__":
    main()
