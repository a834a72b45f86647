"""Pipeline stage: train both distance networks briefly and evaluate them on held-out sets
(`gms_jax.distance`); checkpoints and evaluations under `distance/env` and `distance/self`."""

from __future__ import annotations

from pathlib import Path

from gms_jax.config import PipelineConfig
from gms_jax.distance import NetConfig, TrainConfig, load_checkpoint, train
from gms_jax.distance.evaluate import evaluate_checkpoint
from gms_jax.pipeline.stage import StageResult
from gms_jax.robot import geometry_hash, load_dual_arm


def run(cfg: PipelineConfig, out_dir: Path) -> StageResult:
    d = cfg.distance
    robot = load_dual_arm()
    rows, metrics, checks, figures = [], {}, {}, []
    for kind, batch, size in (
        ("env", d.env_batch, d.eval_env),
        ("self", d.self_batch, d.eval_self),
    ):
        path = out_dir / "distance" / kind
        is_self = kind == "self"
        train_cfg = TrainConfig(steps=d.steps, batch=batch, lr=3e-3, warmup=50,
                                eval_every=max(d.steps // 4, 1), checkpoint_every=d.steps,
                                val_size=2048 if is_self else 16, seed=cfg.seed,
                                data_reuse=d.self_data_reuse if is_self else 1,
                                nearest_weight=d.self_nearest_weight if is_self else 0)  # fmt: skip
        net = NetConfig(kind=kind, hidden=tuple(d.hidden), features=d.features,
                        pair_heads=d.pair_heads and is_self,
                        capsule_heads=d.capsule_heads and not is_self,
                        pairwise=d.pairwise and is_self)  # fmt: skip
        record = train(net, train_cfg, robot, path, progress=False)
        ev = evaluate_checkpoint(path, robot, size, seed=1000 + cfg.seed)["metrics"]
        first, last = record["history"][0]["val_mae"], record["final"]["val_mae"]
        shape = "x".join(map(str, d.hidden)) + (" pairwise" if net.pairwise else "")
        rows.append((f"{kind} network ({shape}, {d.features}, {d.steps} steps)",
                     f"val MAE {1e3 * first:.0f} -> {1e3 * last:.0f} mm in "
                     f"{record['train_time_s']:.0f} s; held-out MAE {1e3 * ev['mae']:.1f} mm, "
                     f"band {1e3 * ev['band_mae']:.1f} mm, grad cosine "
                     f"{ev['grad_cosine_band']:.3f}, false-safe "
                     f"{100 * ev['false_safe_rate']:.2f} %"))  # fmt: skip
        rows.append((f"{kind} checkpoint", f"[{path.name}](distance/{kind}/eval.md)"))
        metrics[kind] = {"train": {k: record[k] for k in ("steps", "train_time_s", "final")},
                         "eval": ev}  # fmt: skip
        checks[f"{kind} network: training lowers the validation MAE"] = last < first
        load_checkpoint(path, kind, geometry_hash(robot.astype("float32")))  # raises if unusable
        checks[f"{kind} checkpoint reloads with a matching manifest and hashes"] = True
        figures.append(path / "error_vs_distance.png")
    rows.append(("note", "CPU-sized: `python experiments/train_distance.py train=gpu` trains the "
                         "full 4 x 256 models (docs/results.md)"))  # fmt: skip
    return StageResult("Learned distances (train + evaluate)", metrics, rows, figures, checks)
