"""Learned distances: Flax networks for d_env and d_self, their data, training, evaluation and
the `LearnedDistance` model (DESIGN.md: a `DistanceModel` beside the exact geometry)."""

from gms_jax.distance.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from gms_jax.distance.data import EnvSampling, SelfSampling, env_batch, held_out_set, self_batch
from gms_jax.distance.model import LearnedDistance
from gms_jax.distance.nets import NetConfig, make_net
from gms_jax.distance.train import TrainConfig, train

__all__ = [
    "Checkpoint",
    "CheckpointError",
    "EnvSampling",
    "LearnedDistance",
    "NetConfig",
    "SelfSampling",
    "TrainConfig",
    "env_batch",
    "held_out_set",
    "load_checkpoint",
    "make_net",
    "save_checkpoint",
    "self_batch",
    "train",
]
