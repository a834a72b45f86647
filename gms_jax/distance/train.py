"""Training of the distance networks (optax), data generated inside the jitted step.

Loss: L1 on every output (env: each link's distance, or with capsule heads each capsule's;
self: the minimum, or with pair heads each capsule pair's distance plus the L1 of their
minimum), weighted by
1 + band_weight below `band` (the region the QP acts in; pair heads optionally + nearest_weight
on the pairs within nearest_margin of the sample's minimum); optionally + grad_weight x the L1
error of the directional derivative along a random joint direction v (one JVP of the network
and one of the exact geometry per sample: gradient matching at the cost of a forward pass;
env: each link's derivative, self: the minimum's, or with pair heads every pair's, weighted as
their values). A pairwise self network can train each sample on a subset of its 144 pairs
(`pairs_nearest` nearest by label plus `pairs_random` drawn from the rest, the latter weighted
by (144 - pairs_nearest) / pairs_random so that the loss is the all-pairs loss in expectation):
the network's work per sample falls by 144 / (pairs_nearest + pairs_random).
Schedule: linear warm-up then cosine decay from lr to lr_end (Adam), over `steps` or over what
fits `time_budget_s`. The random stream of step k is fold_in(seed, k) (with `data_reuse` > 1,
its pick from the pool of fold_in(fold_in(seed, POOL_STREAM), k // refresh)), so a resumed run
draws exactly the batches of an uninterrupted one.
Checkpoints every `checkpoint_every` steps and at the end (`checkpoint.py`); `resume=True`
continues from the directory's checkpoint.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from gms_jax import constants as C
from gms_jax.checks import require
from gms_jax.distance import data as D
from gms_jax.distance.checkpoint import load_checkpoint, load_opt_state, save_checkpoint
from gms_jax.distance.kinematic import KinematicChain
from gms_jax.distance.nets import NetConfig, make_net, min_distance
from gms_jax.robot import geometry_hash
from gms_jax.robot.model import DualArm

CALIBRATION_STEPS = 200  # steps timed (after compilation) to size a time-budgeted run
POOL_BATCHES = 8  # batches per generated pool with data_reuse > 1
POOL_STREAM = 0x5EED  # fold_in(seed, POOL_STREAM): the pools' random stream


@dataclass(frozen=True)
class TrainConfig:
    """Training options (see the module docstring).

    Attributes:
        steps: optimiser steps.
        batch: configurations per step (env: each with 12 x 110 points) or samples (self).
        lr, lr_end, warmup: Adam schedule.
        band, band_weight: loss weight 1 + band_weight where the label < band [m].
        grad_weight: weight of the directional-derivative term (0: off).
        nearest_weight, nearest_margin: self network with pair heads: extra loss weight on the
            pairs within nearest_margin [m] of the configuration's minimum (the heads that
            decide d_self and its gradient; 0: off).
        pairs_nearest, pairs_random: pairwise self network: per sample, the loss on its
            pairs_nearest pairs of smallest label (the exact minimum's among them; the minimum
            term over these) and pairs_random others at random (module docstring); 0, 0: all
            144 pairs.
        eval_every, checkpoint_every: in steps.
        val_size: validation configurations (env) or samples (self), fixed from seed + 1.
        seed: data and initialisation seed.
        time_budget_s: if set, the run's length is fixed after CALIBRATION_STEPS steps to what
            fits the budget (at most `steps`) and refitted at every evaluation to the rate
            since the last one: shortened when it no longer fits (e.g. another job took part
            of the card), lengthened when the rate has climbed; the schedule decays to lr_end
            at its end (`fit_total`).
        data_reuse: 1 draws every step's batch afresh; r > 1 generates a pool of POOL_BATCHES
            batches every POOL_BATCHES * r steps and draws each step's batch from it (a
            random subset), so every labelled sample serves r steps on average and the label
            cost per step falls by r (the self network's importance-resampled labels cost
            ~80 % of its step on this CPU).
    """

    steps: int = 2000
    batch: int = 8
    lr: float = 2e-3
    lr_end: float = 2e-5
    warmup: int = 100
    band: float = 0.2
    band_weight: float = 4.0
    grad_weight: float = 0.0
    nearest_weight: float = 0.0
    nearest_margin: float = 0.02
    pairs_nearest: int = 0
    pairs_random: int = 0
    eval_every: int = 250
    checkpoint_every: int = 1000
    val_size: int = 16
    seed: int = 0
    time_budget_s: float | None = None
    data_reuse: int = 1
    env_sampling: D.EnvSampling = field(default_factory=D.EnvSampling)
    self_sampling: D.SelfSampling = field(default_factory=D.SelfSampling)

    def __post_init__(self):
        for name, cls in (("env_sampling", D.EnvSampling), ("self_sampling", D.SelfSampling)):
            value = getattr(self, name)
            if isinstance(value, dict):  # from a config file or `to_dict`
                object.__setattr__(self, name, cls(**value))
        require("train", ">= 1", steps=self.steps, batch=self.batch, eval_every=self.eval_every,
                checkpoint_every=self.checkpoint_every, val_size=self.val_size,
                data_reuse=self.data_reuse)  # fmt: skip
        if not 0 < self.lr_end <= self.lr:
            raise ValueError(f"train.lr must be >= train.lr_end > 0, got {self.lr}, {self.lr_end}")
        if self.time_budget_s is not None and self.time_budget_s <= 0:
            raise ValueError(f"train.time_budget_s must be > 0, got {self.time_budget_s}")
        require("train", ">= 0", warmup=self.warmup, band_weight=self.band_weight,
                grad_weight=self.grad_weight, nearest_weight=self.nearest_weight,
                nearest_margin=self.nearest_margin)  # fmt: skip
        require("train", "> 0", band=self.band)
        n_pairs = C.N_CAPSULES**2
        if self.pairs_nearest or self.pairs_random:
            if not (1 <= self.pairs_nearest and 0 <= self.pairs_random
                    and self.pairs_nearest + self.pairs_random <= n_pairs):  # fmt: skip
                raise ValueError(f"train.pairs_nearest >= 1 and pairs_random >= 0 with their sum "
                                 f"<= {n_pairs} (or both 0: every pair), got "
                                 f"{self.pairs_nearest}, {self.pairs_random}")  # fmt: skip
            if self.grad_weight > 0:
                raise ValueError("train.grad_weight runs on every pair: set pairs_nearest and "
                                 "pairs_random to 0")  # fmt: skip

    def to_dict(self) -> dict:
        return asdict(self)


def learning_rate(cfg: TrainConfig, step: int, total: int) -> float:
    """Linear warm-up to cfg.lr, then cosine decay to cfg.lr_end at step `total`."""
    warmup = min(cfg.warmup, max(total - 1, 0))
    if step < warmup:
        return cfg.lr_end + (cfg.lr - cfg.lr_end) * step / max(warmup, 1)
    frac = min(1.0, (step - warmup) / max(total - warmup, 1))
    return cfg.lr_end + 0.5 * (cfg.lr - cfg.lr_end) * (1 + np.cos(np.pi * frac))


def fit_total(cap: int, done: int, rate: float, remaining_s: float) -> int:
    """Length of a time-budgeted run after `done` steps: the steps that `rate` [steps/s] fits
    into `remaining_s`, never more than `cap` (the configured `steps`) nor fewer than `done`.
    Refitted at every evaluation, it lengthens as well as shortens, so a rate that still climbs
    after the first fit (a card warming up) is not left unused."""
    return max(done, min(cap, done + int(rate * max(remaining_s, 0.0))))


def optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam whose learning rate is a state hyperparameter, set every step from the host
    (`learning_rate`), so a time budget can fix the run's length after it has started."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=cfg.lr)


def _weights(labels, cfg: TrainConfig):
    return 1.0 + cfg.band_weight * (labels < cfg.band)


def make_batch_fn(kind: str, robot: DualArm, cfg: TrainConfig):
    arm = D.local_arm(robot) if kind == "env" else None

    def batch(key):
        if kind == "env":
            return D.env_batch(key, arm, cfg.batch, cfg.env_sampling)
        return D.self_batch(key, robot, cfg.batch, cfg.self_sampling)

    return batch


def make_loss(net, kind: str, robot: DualArm, cfg: TrainConfig):
    arm = D.local_arm(robot) if kind == "env" else None
    if arm is not None and net.cfg.capsule_heads and tuple(arm.capsule_frame) != C.CAPSULE_FRAMES:
        raise ValueError(f"capsule heads assume the capsules of constants.CAPSULES (frames "
                         f"{C.CAPSULE_FRAMES}); this robot's are {arm.capsule_frame}")  # fmt: skip
    if cfg.nearest_weight > 0 and not (kind == "self" and net.cfg.pair_heads):
        raise ValueError(f"train.nearest_weight weighs the self network's capsule pairs; this "
                         f"{kind} network has none (pair_heads: {net.cfg.pair_heads})")  # fmt: skip

    sampled = bool(cfg.pairs_nearest)
    if sampled and not (kind == "self" and net.cfg.pairwise):
        raise ValueError(f"train.pairs_nearest / pairs_random sample a pairwise self network's "
                         f"pairs; this {kind} network is not pairwise (set "
                         f"train.{kind}.pairs_nearest=0 train.{kind}.pairs_random=0)")  # fmt: skip

    def loss(params, batch, key):
        if kind == "env" and net.cfg.capsule_heads:
            pred = net.apply(params, batch.q[:, None, :], batch.points, per_capsule=True)
            label = batch.capsule_labels  # (B, P, 12)
        elif kind == "env":
            pred = net.apply(params, batch.q[:, None, :], batch.points)  # (B, P, 9)
            label = batch.labels
        elif sampled:
            pairs, scale = sample_pairs(jax.random.fold_in(key, 1), batch.pairs,
                                        cfg.pairs_nearest, cfg.pairs_random)  # fmt: skip
            pred = net.apply(params, batch.q, pairs=pairs)  # (B, m)
            label = jnp.take_along_axis(batch.pairs, pairs, axis=-1)
        elif net.cfg.pair_heads:
            pred, label = net.apply(params, batch.q), batch.pairs  # (B, 144)
        else:
            pred, label = net.apply(params, batch.q)[:, 0], batch.d
        w = _weights(label, cfg)
        if cfg.nearest_weight > 0:  # pair heads (checked above)
            w = w + cfg.nearest_weight * (label < batch.d[:, None] + cfg.nearest_margin)
        if sampled:  # the all-pairs mean, in expectation
            value = jnp.sum(scale * w * jnp.abs(pred - label)) / (label.shape[0] * C.N_CAPSULES**2)
        else:
            value = jnp.mean(w * jnp.abs(pred - label))
        if kind == "self":
            w = _weights(batch.d, cfg)  # the minimum's weights (and the gradient term's)
            if net.cfg.pair_heads:
                value = value + jnp.mean(w * jnp.abs(min_distance(pred) - batch.d))
        if cfg.grad_weight > 0:
            v = jax.random.normal(key, batch.q.shape, batch.q.dtype)
            v = v / jnp.linalg.norm(v, axis=-1, keepdims=True)
            if kind == "env":
                f_net = lambda q: net.apply(params, q[:, None, :], batch.points)  # noqa: E731
                f_true = jax.vmap(lambda q, p: D.link_labels(arm, q, p))
                dn = jax.jvp(f_net, (batch.q,), (v,))[1]
                dt = jax.jvp(lambda q: f_true(q, batch.points), (batch.q,), (v,))[1]
            elif net.cfg.pair_heads:  # every pair's derivative: 144 per sample, one JVP
                f_net = lambda q: net.apply(params, q)  # noqa: E731
                f_true = jax.vmap(lambda q: D.self_pairs(robot, q))
                dn = jax.jvp(f_net, (batch.q,), (v,))[1]  # (B, 144)
                dt = jax.jvp(f_true, (batch.q,), (v,))[1]
                w = _weights(batch.pairs, cfg)
            else:
                f_net = lambda q: min_distance(net.apply(params, q))  # noqa: E731
                dn = jax.jvp(f_net, (batch.q,), (v,))[1]
                dt = jax.jvp(jax.vmap(lambda q: D.self_distance(robot, q)), (batch.q,), (v,))[1]
            value = value + cfg.grad_weight * jnp.mean(w * jnp.abs(dn - jax.lax.stop_gradient(dt)))
        return value

    return loss


def sample_pairs(key, labels, nearest: int, random: int):
    """Per sample, the pair indices (B, nearest + random) a sampled step trains on: the
    `nearest` pairs of smallest label (B, 144), then `random` of the others drawn uniformly
    without replacement; and their loss scale (nearest + random,): 1 for the nearest,
    (144 - nearest) / random for the drawn (each stands for that many)."""
    n = labels.shape[-1]
    _, near = jax.lax.top_k(-labels, nearest)
    idx = near
    if random:
        rows = jnp.arange(labels.shape[0])[:, None]
        taken = jnp.zeros(labels.shape, bool).at[rows, near].set(True)
        score = jnp.where(taken, -1.0, jax.random.uniform(key, labels.shape))
        idx = jnp.concatenate([near, jax.lax.top_k(score, random)[1]], axis=-1)
    scale = jnp.concatenate([jnp.ones(nearest), jnp.full(random, (n - nearest) / max(random, 1))])
    return idx, scale.astype(labels.dtype)


def _validation_fn(net, kind: str, cfg: TrainConfig):
    def metrics(params, val):
        if kind == "env":
            pred = net.apply(params, val["q"][:, None, :], val["points"]).min(-1)
            true = val["labels"].min(-1)
        else:
            pred, true = min_distance(net.apply(params, val["q"])), val["d"]
        err = jnp.abs(pred - true)
        band = true < cfg.band
        return {
            "val_mae": err.mean(),
            "val_band_mae": jnp.sum(err * band) / jnp.maximum(band.sum(), 1),
        }

    return jax.jit(metrics)


def train(
    net_cfg: NetConfig,
    cfg: TrainConfig,
    robot: DualArm,
    out_dir: Path,
    resume: bool = False,
    progress: bool = True,
    config_record: dict | None = None,
    stop_after: int | None = None,
) -> dict:
    """Trains a network, checkpointing into out_dir; returns the training record.

    stop_after: end this call (with a checkpoint) after that many steps; a later call with
    resume=True continues the same run. Ctrl-C also checkpoints the current step first.

    The record holds the final validation metrics, the wall time of the steps run here, the
    label histogram of one training batch, and the loss history (every eval_every steps).
    """
    out_dir = Path(out_dir)
    kind = net_cfg.kind
    robot = robot.astype(jnp.float32)  # networks train and run in float32
    lo, hi = (
        (robot.arms.q_min[0], robot.arms.q_max[0]) if kind == "env" else (robot.q_min, robot.q_max)
    )
    net = make_net(net_cfg, np.asarray(lo), np.asarray(hi), KinematicChain.from_robot(robot))
    tx = optimizer(cfg)
    ghash = geometry_hash(robot)
    dtype = robot.dtype
    root = jax.random.PRNGKey(cfg.seed)
    q0 = jnp.zeros(net_cfg.n_joints, dtype)
    params = net.init(jax.random.fold_in(root, -1 & 0x7FFFFFFF), q0,
                      jnp.zeros(3, dtype) if kind == "env" else None)  # fmt: skip
    opt_state = tx.init(params)
    start, manifest_total = 0, None
    if resume and (out_dir / "manifest.json").exists():
        ckpt = load_checkpoint(out_dir, kind, ghash)
        if ckpt.cfg != net_cfg:
            raise ValueError(
                f"{out_dir}: checkpoint architecture {ckpt.cfg} != requested {net_cfg}"
            )
        params = jax.tree.map(lambda x: x.astype(dtype), ckpt.params)
        opt_state = load_opt_state(out_dir, opt_state)
        start = int(ckpt.manifest["step"])
        manifest_total = ckpt.manifest["config"].get("total_steps")
    batch_fn = make_batch_fn(kind, robot, cfg)
    loss_fn = make_loss(net, kind, robot, cfg)
    pool_size, refresh = POOL_BATCHES * cfg.batch, POOL_BATCHES * cfg.data_reuse
    pool_fn = None
    if cfg.data_reuse > 1:
        pool_batch = jax.jit(make_batch_fn(kind, robot, dataclasses.replace(cfg, batch=pool_size)))
        pool_root = jax.random.fold_in(root, POOL_STREAM)

        def pool_fn(k: int):
            """The pool step k draws from (the same for every k of its refresh period)."""
            return pool_batch(jax.random.fold_in(pool_root, k // refresh))

    @jax.jit
    def step(params, opt_state, k, lr, pool):
        opt_state.hyperparams["learning_rate"] = lr
        key = jax.random.fold_in(root, k)
        kb, kl = jax.random.split(key)
        if pool is None:
            batch = batch_fn(kb)
        else:  # a random subset of the pool
            pick = jax.random.permutation(kb, pool_size)[: cfg.batch]
            batch = jax.tree.map(lambda x: x[pick], pool)
        value, grads = jax.value_and_grad(loss_fn)(params, batch, kl)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    val, _ = D.held_out_set(kind, robot, cfg.seed + 1, cfg.val_size)
    val = {k: jnp.asarray(v, dtype) for k, v in val.items()}
    validate = _validation_fn(net, kind, cfg)
    hist_batch = jax.jit(batch_fn)(jax.random.fold_in(root, -2 & 0x7FFFFFFF))
    labels = np.asarray(hist_batch.labels.min(-1) if kind == "env" else hist_batch.d, np.float64)
    labels = labels.ravel()
    # Labels clipped into [-0.1, 1.5] m so that every sample is counted.
    counts, edges = np.histogram(np.clip(labels, -0.1, 1.5), bins=np.linspace(-0.1, 1.5, 33))

    metrics = {k: float(v) for k, v in validate(params, val).items()}
    history = [{"step": start, **metrics}]
    record_cfg = {"net": net_cfg.to_dict(), "train": cfg.to_dict(), **(config_record or {})}

    def save(k, metrics):
        save_checkpoint(out_dir, net, params, geometry_hash=ghash, opt_state=opt_state, step=k,
                        config={**record_cfg, "total_steps": total}, metrics=metrics)  # fmt: skip

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(
            total=int(manifest_total or cfg.steps), initial=start, desc=f"train {kind}", unit="step"
        )
    t0 = time.perf_counter()
    value = jnp.nan
    total = int(manifest_total) if manifest_total else cfg.steps
    cap = max(total, cfg.steps)  # a time budget may lengthen the run up to the configured steps
    end = total if stop_after is None else min(total, start + stop_after)
    done = start
    mark_step, mark_t = start, t0
    pool = None
    try:
        k = start - 1
        while k + 1 < end:
            k += 1
            lr = learning_rate(cfg, k, total)
            if pool_fn is not None and (pool is None or k % refresh == 0):
                pool = pool_fn(k)  # a resumed run rebuilds its period's pool
            params, opt_state, value = step(params, opt_state, jnp.int32(k), jnp.float32(lr),
                                            pool)  # fmt: skip
            done = k + 1
            timed = done - start
            if cfg.time_budget_s is not None and (
                timed == CALIBRATION_STEPS
                or (timed > CALIBRATION_STEPS and done % cfg.eval_every == 0)
            ):
                jax.block_until_ready(value)  # steps per second since the last measurement
                now = time.perf_counter()
                rate = (done - mark_step) / (now - mark_t)
                total = fit_total(cap, done, rate, cfg.time_budget_s - (now - t0))
                end = total if stop_after is None else min(total, start + stop_after)
                mark_step, mark_t = done, now
                if bar is not None:
                    bar.total = total
                    bar.refresh()
            elif cfg.time_budget_s is not None and timed == CALIBRATION_STEPS // 2:
                jax.block_until_ready(value)  # compiled: the rate is timed from here
                mark_step, mark_t = done, time.perf_counter()
            if done % cfg.eval_every == 0 or done == end:
                metrics = {k_: float(v) for k_, v in validate(params, val).items()}
                metrics["loss"] = float(value)
                history.append({"step": done, **metrics})
                if not np.isfinite(metrics["loss"]):
                    raise FloatingPointError(f"training diverged at step {done} (loss {value})")
            if done % cfg.checkpoint_every == 0 or done == end:
                save(done, metrics)
            if bar is not None:
                bar.update(1)
                if done % cfg.eval_every == 0:
                    bar.set_postfix(loss=f"{float(value):.2e}",
                                    val_mae_mm=f"{1e3 * metrics['val_mae']:.2f}")  # fmt: skip
    except KeyboardInterrupt:
        save(done, metrics)  # nothing lost: resume=True continues from here
        raise
    jax.block_until_ready(params)
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    if start >= end:
        save(done, metrics)
    return {
        "kind": kind,
        "steps": done,
        "total_steps": total,
        "resumed_from": start,
        "train_time_s": wall,
        "final": metrics,
        "history": history,
        "label_histogram": {"edges": edges.tolist(), "counts": counts.tolist()},
        "geometry_hash": ghash,
        "checkpoint": str(out_dir),
    }
