"""Benchmark helpers shared by the `experiments/bench_*.py` scripts (host side)."""

from gms_jax.bench.timing import merge_results, platform_info, time_fn

__all__ = ["merge_results", "platform_info", "time_fn"]
