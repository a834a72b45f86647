"""The main job: each capability contributes one stage (see experiments/pipeline.py)."""

from gms_jax.pipeline.run import STAGES, run_pipeline
from gms_jax.pipeline.stage import StageResult, write_report

__all__ = ["STAGES", "StageResult", "run_pipeline", "write_report"]
