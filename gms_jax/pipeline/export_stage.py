"""Pipeline stage: export the distance stage's networks and the sweep's best parameters to a
bundle (`gms_jax.export`), then run it in the real-time loop (`gms_jax.sim.realtime_loop`):
the paper scenario in C MuJoCo at 40 Hz in wall-clock time, and briefly at 1 kHz."""

from __future__ import annotations

import json
from pathlib import Path

from gms_jax.config import PipelineConfig
from gms_jax.export import export_bundle, load_params
from gms_jax.pipeline.stage import StageResult
from gms_jax.realtime import Controller
from gms_jax.sim.realtime_loop import run_rates


def run(cfg: PipelineConfig, out_dir: Path) -> StageResult:
    e = cfg.export
    best = out_dir / "sweep" / "best_params.json"
    params = load_params(best if best.is_file() else None)
    bundle = out_dir / "export" / "bundle"
    source = {"params": str(best) if best.is_file() else None}
    nets = out_dir / "distance"
    manifest = export_bundle(bundle, nets / "env", nets / "self", params, source=source)
    Controller.from_bundle(bundle)  # validates schema, hashes, shapes without JAX
    m = json.loads(manifest.read_text())
    onnx = {k: v["onnx_max_abs_diff_vs_flax"] for k, v in m["networks"].items()}
    loop_dir = out_dir / "export" / "realtime"
    slow = run_rates(bundle, [40.0], e.duration_s, e.candidates, 128, cfg.seed, loop_dir,
                     rerun=False, progress=False)["rates"]["40.0"]  # fmt: skip
    fast = run_rates(bundle, [e.fast_rate_hz], e.fast_duration_s, e.candidates, 128, cfg.seed,
                     loop_dir / "fast", rerun=False, progress=False)  # fmt: skip
    fast = fast["rates"][str(e.fast_rate_hz)]
    sm = slow["metrics"]
    rows = [
        ("bundle", f"{len(m['files'])} files + manifest, ONNX vs Flax max |diff| "
                   f"{max(v for v in onnx.values() if v is not None):.1e} m; QP parameters "
                   f"from {'the sweep' if best.is_file() else 'the paper'}"),
        ("40 Hz loop", f"{slow['steps']} steps ({e.duration_s} s, C MuJoCo, wall clock): "
                       f"{slow['deadline_misses']} deadline misses, step latency p50 / p99 "
                       f"{slow['latency_p50_us']:.0f} / {slow['latency_p99_us']:.0f} us; "
                       f"min d_env {sm['min_d_env']:.3f} m, min d_self {sm['min_d_self']:.3f} m, "
                       f"mean pos error {sm['mean_pos_error']:.3f} m"),
        (f"{e.fast_rate_hz:g} Hz loop", f"{fast['steps']} steps: {fast['deadline_misses']} "
                                        f"deadline misses (period {fast['period_us']:.0f} us, "
                                        f"p50 {fast['latency_p50_us']:.0f} us)"),
        ("loop report", "[export/realtime/realtime.md](export/realtime/realtime.md)"),
    ]  # fmt: skip
    checks = {
        "the bundle validates and loads in the numpy controller": True,
        "ONNX matches Flax to 1e-5": all(v is None or v < 1e-5 for v in onnx.values()),
        "the 40 Hz loop is collision-free (exact geometry)": bool(sm["collision_free"]),
        "the 40 Hz loop misses no deadline": slow["deadline_misses"] == 0,
    }
    metrics = {"onnx_max_abs_diff": onnx, "loop_40hz": slow, "loop_fast": fast}
    return StageResult("Export + real-time loop", metrics, rows,
                       [loop_dir / "latency.png"], checks)  # fmt: skip
