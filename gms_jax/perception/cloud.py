"""The observation the paper's perception gives the controller: a masked obstacle cloud.

The real system fuses three RGB-D cameras, keeps points within r_cap of the arms' link
segments and removes the points that belong to the robot (FACTS 6). Here, with static shapes:

1. `sample_obstacle_cloud`: points on the camera-visible surface of each obstacle sphere, with
   optional Gaussian noise and random dropout; invalid obstacles and failed samples are masked.
2. `vicinity_mask`: keep points within r_cap of any vicinity segment of either arm.
3. `remove_robot_points`: drop points on or inside the robot's own capsules.
`observe` composes the three; the controller only ever sees its masked points, never centres.

Not modelled: occlusion of one obstacle by another or by the robot, the table, depth-dependent
noise. Every function is written for one observation (vmap over a batch) and follows the dtype
of its inputs.
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np

from gms_jax import constants as C
from gms_jax.geometry import point_capsule_distance, point_segment_distance
from gms_jax.robot import DualArm, capsules_world, vicinity_segments

# The paper's three RGB-D cameras, world frame (= left base) [m]. Their poses are not
# published: these are ASSUMED plausible positions around the table, all looking at the shared
# workspace (~(0.35, -0.3, 0.2)): one in front and above, one at each side beyond the arms'
# bases and the paper's sphere orbits (y in [0.2, 0.4] and [-1.0, -0.8]).
DEFAULT_CAMERAS = np.array(
    [
        [1.3, -0.3, 0.9],  # front, facing the arms
        [0.4, 0.9, 0.9],  # left side (+y), above
        [0.2, -1.5, 0.9],  # right side (-y), above
    ]
)
N_CANDIDATES = 4  # rejection-sampling attempts per point: fill rate 1 - (1 - f)^4 at visibility f
ROBOT_MARGIN = 0.01  # [m] points closer than this to a robot capsule count as the robot's


def _check_static(n_per_obstacle, n_candidates, noise_std, dropout) -> None:
    for name, n in (("n_per_obstacle", n_per_obstacle), ("n_candidates", n_candidates)):
        if not isinstance(n, numbers.Integral) or n < 1:
            raise ValueError(f"{name} must be a static int >= 1, got {n!r}")
    if isinstance(noise_std, numbers.Real) and not float(noise_std) >= 0:
        raise ValueError(f"noise_std must be >= 0 [m], got {noise_std}")
    if isinstance(dropout, numbers.Real) and not 0 <= float(dropout) <= 1:
        raise ValueError(f"dropout must be in [0, 1], got {dropout}")


def sample_obstacle_cloud(
    key: jax.Array,
    centres: jax.Array,
    radii: jax.Array,
    valid: jax.Array,
    cameras: jax.Array | np.ndarray = DEFAULT_CAMERAS,
    n_per_obstacle: int = 64,
    noise_std: float | jax.Array = 0.0,
    dropout: float | jax.Array = 0.0,
    *,
    n_candidates: int = N_CANDIDATES,
) -> tuple[jax.Array, jax.Array]:
    """Points sampled uniformly on the camera-visible part of each obstacle sphere.

    A surface point p with outward normal n is visible from a camera at o when n . (o - p) > 0
    (the cap a camera at distance D sees, cos(angle to o) > r / D; a little less than a
    hemisphere). Each point draws `n_candidates` uniform directions and keeps the first visible
    one, which is exactly uniform on the union of the visible caps; if none is visible, the
    point is masked (static shape).

    Args:
        key: PRNG key.
        centres: (K, 3) sphere centres, world [m].
        radii: (K,) sphere radii [m].
        valid: (K,) bool; invalid spheres give only masked points.
        cameras: (C, 3) camera positions, world [m].
        n_per_obstacle: static number of points per sphere.
        noise_std: std of isotropic Gaussian noise added to each point [m] (>= 0).
        dropout: probability that a point is lost (masked) (in [0, 1]).
        n_candidates: static number of directions tried per point.

    Returns:
        points: (K * n_per_obstacle, 3) world [m], sphere-major; finite everywhere.
        mask: (K * n_per_obstacle,) bool, the valid (observed) points.
    """
    _check_static(n_per_obstacle, n_candidates, noise_std, dropout)
    centres = jnp.asarray(centres)
    dtype = centres.dtype
    radii, cameras = jnp.asarray(radii, dtype), jnp.asarray(cameras, dtype)
    k = centres.shape[0]
    k_dir, k_noise, k_drop = jax.random.split(key, 3)
    # Normalised Gaussians are uniform on the sphere; a zero vector has probability 0, and the
    # floor keeps even that case finite.
    d = jax.random.normal(k_dir, (k, n_per_obstacle, n_candidates, 3), dtype)
    d = d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), jnp.finfo(dtype).tiny)
    p = centres[:, None, None] + radii[:, None, None, None] * d
    to_camera = cameras[None, None, None] - p[..., None, :]  # (K, n, m, C, 3)
    visible = jnp.any(jnp.einsum("knmx,knmcx->knmc", d, to_camera) > 0, axis=-1)
    first = jnp.argmax(visible, axis=-1)  # first visible candidate (0 if none)
    points = jnp.take_along_axis(p, first[..., None, None], axis=2)[:, :, 0]
    points = points + jnp.asarray(noise_std, dtype) * jax.random.normal(
        k_noise, points.shape, dtype
    )
    kept = jax.random.uniform(k_drop, (k, n_per_obstacle), dtype) >= dropout
    mask = jnp.any(visible, axis=-1) & kept & jnp.asarray(valid, bool)[:, None]
    return points.reshape(-1, 3), mask.reshape(-1)


def vicinity_mask(
    robot: DualArm, q: jax.Array, points: jax.Array, mask: jax.Array, r_cap: float = C.R_CAP
) -> jax.Array:
    """The paper's point filter: mask (N,) & (within r_cap [m] of a vicinity segment).

    Args:
        robot: the dual arm; q: (14,) [rad].
        points: (N, 3) world [m]; mask: (N,) bool.
        r_cap: vicinity capsule radius [m] (FACTS 5c).
    """
    a, b = vicinity_segments(robot, q)  # (2, 8, 3) each
    a, b = a.reshape(-1, 3), b.reshape(-1, 3)
    per_segment = jax.vmap(point_segment_distance, in_axes=(None, 0, 0))
    dist = jax.vmap(per_segment, in_axes=(0, None, None))(points, a, b)  # (N, 16)
    return mask & (dist.min(axis=-1) <= r_cap)


def remove_robot_points(
    robot: DualArm,
    q: jax.Array,
    points: jax.Array,
    mask: jax.Array,
    margin: float = ROBOT_MARGIN,
) -> jax.Array:
    """Drops points on or inside the robot: mask (N,) & (capsule signed distance >= margin).

    The paper removes the robot from the camera cloud. Here the cloud holds only obstacle
    points, so this drops the obstacle surface in contact with (or within `margin` [m] of) the
    arm, which the real filter removes as well.

    Args:
        robot: the dual arm; q: (14,) [rad].
        points: (N, 3) world [m]; mask: (N,) bool.
        margin: points with signed distance below this to any capsule are removed [m].
    """
    caps = capsules_world(robot, q)
    a, b, r = caps.a.reshape(-1, 3), caps.b.reshape(-1, 3), caps.radius.reshape(-1)
    per_capsule = jax.vmap(point_capsule_distance, in_axes=(None, 0, 0, 0))
    dist = jax.vmap(per_capsule, in_axes=(0, None, None, None))(points, a, b, r)  # (N, 24)
    return mask & (dist.min(axis=-1) >= margin)


def observe(
    key: jax.Array,
    robot: DualArm,
    q: jax.Array,
    centres: jax.Array,
    radii: jax.Array,
    valid: jax.Array,
    *,
    cameras: jax.Array | np.ndarray = DEFAULT_CAMERAS,
    n_per_obstacle: int = 64,
    noise_std: float | jax.Array = 0.0,
    dropout: float | jax.Array = 0.0,
    r_cap: float = C.R_CAP,
    margin: float = ROBOT_MARGIN,
) -> tuple[jax.Array, jax.Array]:
    """The controller's observation: sample, vicinity filter, robot removal (module docstring).

    Args: as `sample_obstacle_cloud`, `vicinity_mask` and `remove_robot_points`; centres (K, 3)
        world [m], radii (K,), valid (K,) as `gms_jax.sim.obstacles_at` returns them.

    Returns:
        points: (K * n_per_obstacle, 3) world [m]; mask: (K * n_per_obstacle,) bool.
    """
    points, mask = sample_obstacle_cloud(
        key, centres, radii, valid, cameras, n_per_obstacle, noise_std, dropout
    )
    mask = vicinity_mask(robot, q, points, mask, r_cap)
    return points, remove_robot_points(robot, q, points, mask, margin)
