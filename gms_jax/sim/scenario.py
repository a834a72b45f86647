"""Scenarios as data: TCP targets and obstacles as closed-form functions of time.

A `Scenario` is a pytree of arrays with static sizes (2 arms, `MAX_OBSTACLES` obstacle slots
with a validity mask), so a batch of scenarios is one `vmap` axis and a rollout only evaluates
`targets_at` / `obstacles_at` at its control times.

Targets (one ellipse per arm, in a per-arm frame F, world <- F = `ellipse_frame`):
    theta = speed t + phase,   p_F(t) = centre + (a cos theta, b sin theta, 0)
    p_world = T_world_F p_F,   R_world_TCP = R_world_F target_rot
Obstacles (spheres on elliptic orbits, world frame):
    theta = speed t + phase,   c(t) = centre + cos(theta) axes[0] + sin(theta) axes[1]
A zero orbit axis gives a back-and-forth line sweep; zero speed a fixed target or sphere.

Constructors: `paper_scenario` (FACTS 6 exactly), `randomized_scenario` (drawn from a key,
jit/vmap-able), `self_collision_scenario`, `obstacle_scenario`, and `make_scenario(name, ...)`.
Each validates its result (`Scenario.validate`) before anything compiles.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gms_jax import constants as C
from gms_jax.geometry.primitives import sphere_capsule_distance
from gms_jax.robot.kinematics import capsules_world

MAX_OBSTACLES = 4
FIXED_CAPSULES = (0, 1)  # link 0 and link 1 (`constants.CAPSULES`): no joint moves them
FIXED_BALL = 2  # link 2's capsule is centred on the shoulder, on joint 1's axis
# Padding slots sit far below the table with radius 0, so a consumer that forgets the mask
# still sees no contact.
PAD_CENTRE = (0.0, 0.0, -10.0)
ORTHO_TOL = 1e-5  # [1] rotation orthonormality, loose enough for float32 construction

# Tool pointing down in a base frame: tool z = (0, 0, -1), tool y = (0, -1, 0), so x = y cross z
# = (1, 0, 0) (FACTS 6); columns are the tool axes.
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])

# The paper's benchmark (FACTS 6): tick k = PAPER_TICK0 + PAPER_RATE_HZ t, k in [1000, 1900].
PAPER_TICK0 = 1000
PAPER_RATE_HZ = 50.0
PAPER_DURATION_S = (1900 - PAPER_TICK0) / PAPER_RATE_HZ  # 18 s

_SHAPES = {
    "ellipse_frame": (2, 4, 4),
    "ellipse_centre": (2, 3),
    "ellipse_axes": (2, 2),
    "ellipse_speed": (2,),
    "ellipse_phase": (2,),
    "target_rot": (2, 3, 3),
    "obstacle_centre": (MAX_OBSTACLES, 3),
    "obstacle_axes": (MAX_OBSTACLES, 2, 3),
    "obstacle_speed": (MAX_OBSTACLES,),
    "obstacle_phase": (MAX_OBSTACLES,),
    "obstacle_radius": (MAX_OBSTACLES,),
    "obstacle_valid": (MAX_OBSTACLES,),
    "q0": (C.N_JOINTS,),
    "duration_s": (),
}


@struct.dataclass
class Scenario:
    """One scenario (module docstring for the formulas). Arm axis: (left, right).

    Attributes:
        ellipse_frame: (2, 4, 4) world <- F, the frame each arm's ellipse is written in.
        ellipse_centre: (2, 3) ellipse centre in F [m]; its z is the plane height.
        ellipse_axes: (2, 2) semi-axes (a, b) along F's x and y [m] (>= 0).
        ellipse_speed: (2,) signed angular speed [rad/s]; ellipse_phase: (2,) [rad].
        target_rot: (2, 3, 3) TCP target orientation F <- TCP.
        obstacle_centre: (4, 3) orbit centres, world [m].
        obstacle_axes: (4, 2, 3) two world vectors spanning each orbit, scaled by its radii [m].
        obstacle_speed: (4,) [rad/s]; obstacle_phase: (4,) [rad].
        obstacle_radius: (4,) sphere radii [m] (> 0 where valid, 0 in padding slots).
        obstacle_valid: (4,) bool, which slots hold an obstacle.
        q0: (14,) start configuration [rad].
        duration_s: () rollout length [s] (> 0).
    """

    ellipse_frame: jax.Array
    ellipse_centre: jax.Array
    ellipse_axes: jax.Array
    ellipse_speed: jax.Array
    ellipse_phase: jax.Array
    target_rot: jax.Array
    obstacle_centre: jax.Array
    obstacle_axes: jax.Array
    obstacle_speed: jax.Array
    obstacle_phase: jax.Array
    obstacle_radius: jax.Array
    obstacle_valid: jax.Array
    q0: jax.Array
    duration_s: jax.Array

    @classmethod
    def create(cls, dtype=None, **fields) -> Scenario:
        """Casts every field (floats to `dtype`, default float64 under x64 else float32;
        `obstacle_valid` to bool), checks shapes and, for concrete values, `validate`s."""
        missing = set(_SHAPES) - set(fields)
        unknown = set(fields) - set(_SHAPES)
        if missing or unknown:
            raise ValueError(
                f"Scenario fields: missing {sorted(missing)}, unknown {sorted(unknown)}"
            )
        dtype = dtype or jnp.asarray(0.0).dtype
        arrays = {
            k: jnp.asarray(v, bool if k == "obstacle_valid" else dtype) for k, v in fields.items()
        }
        for name, arr in arrays.items():
            if arr.shape != _SHAPES[name]:
                raise ValueError(
                    f"Scenario.{name} must have shape {_SHAPES[name]}, got {arr.shape}"
                )
        return cls(**arrays).validate()

    def validate(self) -> Scenario:
        """Raises ValueError naming the first invalid field; traced values are not checked."""
        leaves = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if any(isinstance(v, jax.core.Tracer) for v in leaves.values()):
            return self
        v = {k: np.asarray(x) for k, x in leaves.items()}
        for name, arr in v.items():
            if name != "obstacle_valid" and not np.all(np.isfinite(arr)):
                raise ValueError(f"Scenario.{name} must be finite")
        if v["obstacle_valid"].dtype != np.bool_:
            raise ValueError("Scenario.obstacle_valid must be bool")
        radius, valid = v["obstacle_radius"], v["obstacle_valid"]
        frame = v["ellipse_frame"]
        rules = [
            ("duration_s", v["duration_s"] > 0, "> 0 [s]"),
            ("obstacle_radius", np.all(radius >= 0) and np.all(radius[valid] > 0),
             ">= 0, and > 0 for valid obstacles [m]"),
            ("ellipse_axes", np.all(v["ellipse_axes"] >= 0), ">= 0 [m]"),
            ("ellipse_frame", np.allclose(frame[:, 3], [0, 0, 0, 1])
             and _is_rotation(frame[:, :3, :3]), "transforms with a proper rotation"),
            ("target_rot", _is_rotation(v["target_rot"]), "proper rotations"),
        ]  # fmt: skip
        for name, ok, rule in rules:
            if not ok:
                raise ValueError(f"Scenario.{name} must be {rule}, got {v[name]}")
        return self

    @property
    def n_obstacles(self) -> jax.Array:
        """() int number of valid obstacle slots."""
        return jnp.sum(self.obstacle_valid)


def _is_rotation(r: np.ndarray) -> bool:
    eye = np.broadcast_to(np.eye(3), r.shape)
    ortho = np.max(np.abs(np.swapaxes(r, -1, -2) @ r - eye)) < ORTHO_TOL
    return bool(ortho and np.all(np.linalg.det(r) > 0))


def _ellipse_point(frame, centre, axes, theta) -> jax.Array:
    """World point (..., 3) of an ellipse (frame (..., 4, 4), centre (..., 3) and semi-axes
    (..., 2) in it) at angle theta (...,) (module docstring)."""
    a, b = axes[..., 0], axes[..., 1]
    offset = jnp.stack([a * jnp.cos(theta), b * jnp.sin(theta), jnp.zeros_like(theta)], -1)
    return jnp.einsum("...ij,...j->...i", frame[..., :3, :3], centre + offset) + frame[..., :3, 3]


def _orbit_point(centre, axes, theta) -> jax.Array:
    """World point (..., 3) of an obstacle orbit (centre (..., 3), axes (..., 2, 3)) at theta."""
    return (
        centre
        + jnp.cos(theta)[..., None] * axes[..., 0, :]
        + jnp.sin(theta)[..., None] * axes[..., 1, :]
    )


def targets_at(scn: Scenario, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """TCP targets at time t [s]: positions (2, 3) world [m], rotations (2, 3, 3) world <- TCP."""
    theta = scn.ellipse_speed * t + scn.ellipse_phase
    pos = _ellipse_point(scn.ellipse_frame, scn.ellipse_centre, scn.ellipse_axes, theta)
    return pos, scn.ellipse_frame[:, :3, :3] @ scn.target_rot


def obstacles_at(scn: Scenario, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Obstacles at time t [s]: centres (4, 3) world [m], radii (4,) [m], valid (4,) bool."""
    theta = scn.obstacle_speed * t + scn.obstacle_phase
    centres = _orbit_point(scn.obstacle_centre, scn.obstacle_axes, theta)
    return centres, scn.obstacle_radius, scn.obstacle_valid


def _dtype(robot, dtype):
    return dtype or (robot.dtype if robot is not None else None)


def homogeneous(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """(4, 4) transform from a rotation (3, 3) and a translation (3,) [m]."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, pos
    return T


def orthonormalised(T: np.ndarray) -> np.ndarray:
    """T (4, 4) with its rotation replaced by the nearest rotation (polar decomposition), as
    `gms_jax.robot.load_dual_arm_spec` does for the paper's right base."""
    u, _, vt = np.linalg.svd(np.asarray(T, np.float64)[:3, :3])
    return homogeneous(u @ vt, np.asarray(T, np.float64)[:3, 3])


def base_frames(robot=None) -> np.ndarray:
    """(2, 4, 4) world <- arm base of (left, right): the robot's if given, else the paper's
    (left base = world, right base = orthonormalised `constants.T_LEFT_RIGHT_PAPER`)."""
    if robot is None:
        return np.stack([np.eye(4), orthonormalised(C.T_LEFT_RIGHT_PAPER)])
    rot, pos = (np.asarray(x, np.float64) for x in (robot.arms.base_rot, robot.arms.base_pos))
    return np.stack([homogeneous(r, p) for r, p in zip(rot, pos, strict=True)])


def pad_obstacles(centre, axes, speed, phase, radius) -> dict[str, np.ndarray]:
    """Obstacle fields padded to `MAX_OBSTACLES` slots (numpy; k <= 4 given as sequences)."""
    k = len(radius)
    if k > MAX_OBSTACLES:
        raise ValueError(f"at most {MAX_OBSTACLES} obstacles, got {k}")
    pad = MAX_OBSTACLES - k

    def padded(x, fill, shape):
        x = np.asarray(x, np.float64).reshape((k, *shape))
        return np.concatenate([x, np.broadcast_to(np.asarray(fill, np.float64), (pad, *shape))])

    return {
        "obstacle_centre": padded(centre, PAD_CENTRE, (3,)),
        "obstacle_axes": padded(axes, 0.0, (2, 3)),
        "obstacle_speed": padded(speed, 0.0, ()),
        "obstacle_phase": padded(phase, 0.0, ()),
        "obstacle_radius": padded(radius, 0.0, ()),
        "obstacle_valid": np.arange(MAX_OBSTACLES) < k,
    }


def paper_scenario(robot=None, *, duration_s: float = PAPER_DURATION_S, dtype=None) -> Scenario:
    """The paper's simulation benchmark, exactly as FACTS 6 writes it (world = left base).

    EE1: x = 0.386 - 0.1 sin(psi), y = -0.1 - 0.2 cos(psi), psi = 0.0075 k + pi/4; EE2 the same
    with (0.506, 0.15) and 7 pi/6, in the right base frame. With k = 1000 + 50 t,
    psi = 0.375 t + 7.5 + pi/4; and -0.1 sin(psi) = 0.1 cos(theta), -0.2 cos(psi) = 0.2 sin(theta)
    for theta = -psi - pi/2: speed -0.375 rad/s, phase -(7.5 + pi/4 + pi/2).
    Spheres (r = 0.03 m, theta_s = 0.012 k = 0.6 t + 12): sphere 1 on theta = theta_s + pi with
    axes (0, 0.1, 0), (0, 0, -0.2) about (0.386, 0.3, 0.2); sphere 2 on theta = theta_s - pi/2
    with axes (0, 0.1, 0), (0, 0, 0.2) about (0.2, -0.9, 0.2).

    Args:
        robot: a `DualArm` whose base poses give the frames (the world = its left base; the
            right targets and orientation are mapped by its right base); None uses the
            paper's transform, orthonormalised.
        duration_s: rollout length [s]; the paper's 18 s by default (shorter for quick runs).
        dtype: float dtype of the leaves (default: the robot's, else the default float).
    """
    frames = base_frames(robot)
    w_ellipse = 0.0075 * PAPER_RATE_HZ
    psi0 = 0.0075 * PAPER_TICK0 + np.array([math.pi / 4, 7 * math.pi / 6])
    w_orbit, theta0 = 0.012 * PAPER_RATE_HZ, 0.012 * PAPER_TICK0
    # The obstacles are given in the left base (= world), mapped by the left base pose.
    rot_l, pos_l = frames[0, :3, :3], frames[0, :3, 3]
    centre = np.array([[0.386, 0.3, 0.2], [0.2, -0.9, 0.2]]) @ rot_l.T + pos_l
    axes = np.array([[[0, 0.1, 0], [0, 0, -0.2]], [[0, 0.1, 0], [0, 0, 0.2]]]) @ rot_l.T
    obstacles = pad_obstacles(
        centre,
        axes,
        [w_orbit] * 2,
        [theta0 + math.pi, theta0 - math.pi / 2],
        [C.OBSTACLE_RADIUS] * 2,
    )
    return Scenario.create(
        dtype=_dtype(robot, dtype),
        ellipse_frame=frames,
        ellipse_centre=[[0.386, -0.1, 0.2], [0.506, 0.15, 0.2]],
        ellipse_axes=[[0.1, 0.2], [0.1, 0.2]],
        ellipse_speed=[-w_ellipse, -w_ellipse],
        ellipse_phase=-psi0 - math.pi / 2,
        target_rot=np.stack([R_DOWN, R_DOWN]),
        q0=C.Q_HOME,
        duration_s=duration_s,
        **obstacles,
    )


# Ranges of `randomized_scenario`: name -> (default, lowest allowed minimum). Each is a
# (min, max) pair of static Python numbers, drawn uniformly.
RANDOM_RANGES = {
    "radius_range": ((0.02, 0.06), 1e-6),  # obstacle radius [m]
    # Every ellipse point stays at this horizontal distance from its base's z axis [m]: where
    # a pointing-down TCP is reachable at heights 0.1-0.35 m (IK-checked: 0.3-0.75 m).
    "reach_range": ((0.31, 0.73), 0.0),
    "azimuth_jitter": ((-0.35, 0.35), -np.inf),  # centre azimuth offset from the paper's [rad]
    "plane_height_range": ((0.15, 0.35), -np.inf),  # ellipse plane z in the base frame [m]
    "semi_axis_x_range": ((0.03, 0.1), 0.0),  # ellipse semi-axis a along base x [m]
    "semi_axis_y_range": ((0.05, 0.2), 0.0),  # ellipse semi-axis b along base y [m]
    "speed_range": ((0.2, 0.6), 0.0),  # |ellipse angular speed| [rad/s], sign random
    "yaw_range": ((-0.5, 0.5), -np.inf),  # TCP turn about the vertical [rad]
    "orbit_jitter": ((-0.1, 0.1), -np.inf),  # orbit centre offset from its anchor [m]
    # obstacles="bodies": the anchor lies this fraction of the way from the arm's shoulder to
    # its ellipse centre, lifted by anchor_lift, i.e. along the upper arm, elbow and forearm.
    "anchor_along_range": ((0.25, 1.0), 0.0),
    "anchor_lift_range": ((0.0, 0.3), -np.inf),  # [m] above the shoulder-to-centre line
    # Orbits as the paper's (radii 0.1 and 0.2 m at 0.6 rad/s): obstacle speeds up to its
    # 0.12 m/s. The earlier design drew radii up to 0.25 m at up to 1 rad/s (0.25 m/s).
    "orbit_radius_range": ((0.05, 0.2), 0.0),  # orbit radii [m]
    "orbit_speed_range": ((0.3, 0.6), 0.0),  # |orbit angular speed| [rad/s], sign random
    "q0_jitter": ((-0.1, 0.1), -np.inf),  # start offset from Q_HOME per joint [rad]
}
# The paper's ellipse centres (FACTS 6), each in its arm's base frame: (0.386, -0.1) and
# (0.506, 0.15), as azimuths [rad] about the base z axis.
_PAPER_AZIMUTH = (math.atan2(-0.1, 0.386), math.atan2(0.15, 0.506))
OBSTACLE_MODES = ("bodies", "targets")
N_CANDIDATES = 16  # orbits drawn per obstacle slot (obstacles="bodies"); the first clear one wins
_PATH_SAMPLES = 64  # points per orbit / target ellipse in the clearance check


def _checked_ranges(overrides: dict) -> dict[str, tuple[float, float]]:
    unknown = set(overrides) - set(RANDOM_RANGES)
    if unknown:
        raise ValueError(f"randomized_scenario: unknown argument(s) {sorted(unknown)}")
    out = {}
    for name, (default, floor) in RANDOM_RANGES.items():
        value = overrides.get(name, default)
        pair = np.asarray(value, np.float64)
        if pair.shape != (2,) or not floor <= pair[0] <= pair[1]:
            raise ValueError(f"{name} must be a (min, max) pair with {floor} <= min <= max, "
                             f"got {value}")  # fmt: skip
        lo, hi = float(pair[0]), float(pair[1])
        out[name] = (lo, hi)
    widest = max(out["semi_axis_x_range"][1], out["semi_axis_y_range"][1])
    if out["reach_range"][1] - out["reach_range"][0] < 2 * widest - 1e-12:
        raise ValueError(f"reach_range {out['reach_range']} must be wider than the largest "
                         f"ellipse diameter {2 * widest} [m]")  # fmt: skip
    return out


def randomized_scenario(
    key: jax.Array,
    robot,
    *,
    n_obstacles_range: tuple[int, int] = (1, MAX_OBSTACLES),
    duration_s: float = PAPER_DURATION_S,
    obstacles: str = "bodies",
    target_clearance: float = 0.06,
    base_clearance: float = 0.1,
    start_clearance: float = 0.1,
    **ranges,
) -> Scenario:
    """A scenario drawn from `key` around the paper's; jit/vmap-able over keys.

    Every number is uniform on a range of `RANDOM_RANGES` (override by keyword):
    per arm, in its own base frame, semi-axes (a, b) from semi_axis_x_range, semi_axis_y_range;
    the centre at the paper's azimuth + azimuth_jitter, at a distance from the base axis drawn
    so that the whole ellipse lies within reach_range, at height plane_height_range; speed
    speed_range with a random sign; phase U(0, 2 pi); the TCP points down, turned about the
    vertical by yaw_range.
    Obstacles: n ~ U{n_obstacles_range} valid slots; each orbits about an anchor of one random
    arm + orbit_jitter (per axis), in a random plane with radii orbit_radius_range, at
    orbit_speed_range with a random sign; radius radius_range. Orbits may dip below the table
    plane (visual only in the MJCF). The anchor (`obstacles`):
      `bodies` (default): a point anchor_along of the way from the arm's shoulder to its
        ellipse centre, lifted by anchor_lift, so the sphere crosses the arm's upper arm, elbow
        or forearm, as the paper's spheres do. Of N_CANDIDATES orbits drawn per slot the
        first is taken whose whole path keeps the sphere's surface >= target_clearance from
        both arms' whole target ellipses and >= base_clearance from both arms' fixed parts
        (link 0, link 1 and the ball of link 2's radius about the shoulder, which no joint
        moves), and whose start keeps >= start_clearance from both arms at q0 (the clearest
        one if none is clear): the targets never force contact with it, it never reaches where
        no joint step can move the arm away (near joint 1's axis), and the scene starts with
        every obstacle beyond lambda.
      `targets`: the arm's ellipse centre, so the sphere crosses the targets and tracking
        them forces contact in most scenarios (the earlier design, kept to reproduce it).
    Start: `constants.Q_HOME` + q0_jitter per joint, clamped to the joint limits.

    Args:
        key: PRNG key (may be traced: vmap over a batch of keys).
        robot: `DualArm` (base frames, joint limits, dtype).
        n_obstacles_range: (min, max) number of obstacles, inclusive, within [0, 4].
        duration_s: rollout length [s] (> 0).
        obstacles: `bodies` or `targets` (above).
        target_clearance, base_clearance, start_clearance: `bodies` clearances [m] (>= 0).
        **ranges: overrides of `RANDOM_RANGES`, static (min, max) pairs.
    """
    n_lo, n_hi = (int(x) for x in n_obstacles_range)
    if not 0 <= n_lo <= n_hi <= MAX_OBSTACLES:
        raise ValueError(f"n_obstacles_range must satisfy 0 <= min <= max <= {MAX_OBSTACLES}, "
                         f"got {n_obstacles_range}")  # fmt: skip
    if not duration_s > 0:
        raise ValueError(f"duration_s must be > 0 [s], got {duration_s}")
    if obstacles not in OBSTACLE_MODES:
        raise ValueError(f"obstacles must be one of {OBSTACLE_MODES}, got {obstacles!r}")
    if not min(target_clearance, base_clearance, start_clearance) >= 0:
        raise ValueError(
            f"target_clearance, base_clearance and start_clearance must be >= 0 "
            f"[m], got {target_clearance}, {base_clearance}, {start_clearance}"
        )
    rng = _checked_ranges(ranges)
    dtype, n_obs = robot.dtype, MAX_OBSTACLES
    names = ("centre", "azimuth", "height", "yaw", "axes", "axes_y", "speed", "sign", "phase",
             "arm", "orbit_c", "plane", "orbit_r", "orbit_w", "orbit_sign", "orbit_phase",
             "radius", "n", "q0")  # fmt: skip
    k = dict(zip(names, jax.random.split(key, len(names)), strict=True))
    k["along"], k["lift"] = jax.random.fold_in(key, 1), jax.random.fold_in(key, 2)

    def draw(name, shape, lo_hi):
        return jax.random.uniform(k[name], shape, dtype, *lo_hi)

    def sign(name, shape):
        return jnp.where(jax.random.bernoulli(k[name], 0.5, shape), 1.0, -1.0).astype(dtype)

    frames = jnp.asarray(base_frames(robot), dtype)
    semi_axes = jnp.stack([draw("axes", (2,), rng["semi_axis_x_range"]),
                           draw("axes_y", (2,), rng["semi_axis_y_range"])], -1)  # fmt: skip
    # |p - centre| <= max(a, b) on the ellipse, so this keeps all of it inside reach_range.
    widest = semi_axes.max(-1)
    lo, hi = rng["reach_range"]
    rho = lo + widest + (hi - lo - 2 * widest) * jax.random.uniform(k["centre"], (2,), dtype)
    azimuth = jnp.asarray(_PAPER_AZIMUTH, dtype) + draw("azimuth", (2,), rng["azimuth_jitter"])
    height = draw("height", (2,), rng["plane_height_range"])
    centre = jnp.stack([rho * jnp.cos(azimuth), rho * jnp.sin(azimuth), height], -1)
    yaw = draw("yaw", (2,), rng["yaw_range"])
    c, s, zero, one = jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw), jnp.ones_like(yaw)
    r_yaw = jnp.stack([jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1),
                       jnp.stack([zero, zero, one], -1)], -2)  # fmt: skip
    centre_world = jnp.einsum("aij,aj->ai", frames[:, :3, :3], centre) + frames[:, :3, 3]
    n_cand = N_CANDIDATES if obstacles == "bodies" else 1
    shape = (n_cand, n_obs)
    arm = jax.random.bernoulli(k["arm"], 0.5, shape).astype(jnp.int32)
    if obstacles == "bodies":
        fixed = _fixed_parts(robot)
        shoulder = fixed[0][:, -1]
        along = draw("along", (*shape, 1), rng["anchor_along_range"])
        lift = draw("lift", shape, rng["anchor_lift_range"])
        anchor = shoulder[arm] + along * (centre_world[arm] - shoulder[arm])
        anchor = anchor.at[..., 2].add(lift)
    else:
        anchor = centre_world[arm]
    orbit_centre = anchor + draw("orbit_c", (*shape, 3), rng["orbit_jitter"])
    plane = jnp.linalg.qr(jax.random.normal(k["plane"], (*shape, 3, 2), dtype))[0]
    orbit_axes = jnp.swapaxes(plane, -1, -2) * draw(
        "orbit_r", (*shape, 2, 1), rng["orbit_radius_range"]
    )
    radius = draw("radius", shape, rng["radius_range"])
    phase = draw("orbit_phase", shape, (0.0, 2 * math.pi))
    q0 = jnp.asarray(C.Q_HOME, dtype) + draw("q0", (C.N_JOINTS,), rng["q0_jitter"])
    q0 = jnp.clip(q0, robot.q_min, robot.q_max)
    if obstacles == "bodies":
        theta = jnp.linspace(0.0, 2 * math.pi, _PATH_SAMPLES, endpoint=False, dtype=dtype)
        ellipses = jax.vmap(lambda f, c, ax: _ellipse_point(f, c, ax, theta))(
            frames, centre, semi_axes
        ).reshape(-1, 3)  # both arms' whole target ellipses
        path = _orbit_point(orbit_centre[..., None, :], orbit_axes[..., None, :, :], theta)
        gap_t = jnp.linalg.norm(path[..., None, :] - ellipses, axis=-1).min((-1, -2)) - radius
        gap_b = _sphere_gap(path, radius[..., None], *(x.reshape(-1, *x.shape[2:]) for x in fixed))
        caps = capsules_world(robot, q0)
        start = _orbit_point(orbit_centre, orbit_axes, phase)
        gap_0 = _sphere_gap(start, radius, *(x.reshape(-1, *x.shape[2:]) for x in
                                             (caps.a, caps.b, caps.radius)))  # fmt: skip
        score = jnp.minimum(
            jnp.minimum(gap_t - target_clearance, gap_b.min(-1) - base_clearance),
            gap_0 - start_clearance,
        )
        pick = jnp.where(jnp.any(score >= 0, 0), jnp.argmax(score >= 0, 0), jnp.argmax(score, 0))
    else:
        pick = jnp.zeros(n_obs, jnp.int32)
    slot = jnp.arange(n_obs)
    orbit_centre, orbit_axes, radius, phase = (
        x[pick, slot] for x in (orbit_centre, orbit_axes, radius, phase)
    )
    valid = slot < jax.random.randint(k["n"], (), n_lo, n_hi + 1)
    orbit_speed = sign("orbit_sign", (n_obs,)) * draw("orbit_w", (n_obs,), rng["orbit_speed_range"])
    return Scenario.create(
        dtype=dtype,
        ellipse_frame=frames,
        ellipse_centre=centre,
        ellipse_axes=semi_axes,
        ellipse_speed=sign("sign", (2,)) * draw("speed", (2,), rng["speed_range"]),
        ellipse_phase=draw("phase", (2,), (0.0, 2 * math.pi)),
        target_rot=r_yaw @ jnp.asarray(R_DOWN, dtype),
        obstacle_centre=jnp.where(valid[:, None], orbit_centre, jnp.asarray(PAD_CENTRE, dtype)),
        obstacle_axes=jnp.where(valid[:, None, None], orbit_axes, 0.0),
        obstacle_speed=jnp.where(valid, orbit_speed, 0.0),
        obstacle_phase=jnp.where(valid, phase, 0.0),
        obstacle_radius=jnp.where(valid, radius, 0.0),
        obstacle_valid=valid,
        q0=q0,
        duration_s=duration_s,
    )


def _sphere_gap(centres, radius, a, b, r) -> jax.Array:
    """(...,) signed distance [m] from spheres (centres (..., 3), radius (...,)) to the nearest
    of the capsules a, b (K, 3), r (K,)."""
    per_caps = jax.vmap(sphere_capsule_distance, in_axes=(None, None, 0, 0, 0))
    flat = jax.vmap(lambda c, rs: per_caps(c, rs, a, b, r).min())
    shape = jnp.broadcast_shapes(centres.shape[:-1], radius.shape)
    c = jnp.broadcast_to(centres, (*shape, 3)).reshape(-1, 3)
    return flat(c, jnp.broadcast_to(radius, shape).reshape(-1)).reshape(shape)


def _fixed_parts(robot):
    """Both arms' parts that no joint moves, as capsules a, b (2, 3, 3), r (2, 3): link 0,
    link 1 (on joint 1's axis) and, last, the ball of link 2's radius about the shoulder (joint
    2's origin, on joint 1's axis), which link 2's capsule (centred there) contains at every
    joint angle."""
    caps = capsules_world(robot, jnp.asarray(C.Q_HOME, robot.dtype))
    mid = 0.5 * (caps.a[:, FIXED_BALL] + caps.b[:, FIXED_BALL])
    fixed = list(FIXED_CAPSULES)
    a = jnp.concatenate([caps.a[:, fixed], mid[:, None]], 1)
    b = jnp.concatenate([caps.b[:, fixed], mid[:, None]], 1)
    r = jnp.concatenate([caps.radius[:, fixed], caps.radius[:, FIXED_BALL, None]], 1)
    return a, b, r


def self_collision_scenario(
    robot=None,
    *,
    centre: tuple[float, float, float] = (0.25, -0.316, 0.35),
    gap: float = 0.06,
    reach: float = 0.15,
    speed: float = 0.5,
    duration_s: float = PAPER_DURATION_S,
    dtype=None,
) -> Scenario:
    """No obstacles; the TCP targets meet between the arms, so only d_self matters.

    Both ellipses (world frame) share `centre` [m] (default: midway between the bases in y,
    0.25 m in front of the left one, 0.35 m high; reachable by both arms) with semi-axes
    (gap / 2, reach) [m] and opposite phases: the targets are point reflections of each other
    through the centre, 2 reach apart at t = 0 (each on its own arm's side) and `gap` apart
    (side by side in x) twice per revolution, closer than the hands are wide, so an unfiltered
    tracker collides (exact d_self reaches -0.1 m along the IK path). TCPs point down.
    `robot` only sets the default dtype.
    """
    if not gap >= 0 or not reach >= 0:
        raise ValueError(f"gap and reach must be >= 0 [m], got {gap}, {reach}")
    frames = np.stack([np.eye(4), np.eye(4)])
    return Scenario.create(
        dtype=_dtype(robot, dtype),
        ellipse_frame=frames,
        ellipse_centre=[centre, centre],
        ellipse_axes=[[gap / 2, reach], [gap / 2, reach]],
        ellipse_speed=[speed, speed],
        ellipse_phase=[math.pi / 2, -math.pi / 2],
        target_rot=np.stack([R_DOWN, R_DOWN]),
        q0=C.Q_HOME,
        duration_s=duration_s,
        **pad_obstacles(np.zeros((0, 3)), np.zeros((0, 2, 3)), [], [], []),
    )


def obstacle_scenario(
    robot=None,
    *,
    n_obstacles: int = 2,
    radius: float = 0.04,
    sweep: float = 0.25,
    obstacle_speed: float = 0.6,
    target_speed: float = 0.1,
    duration_s: float = PAPER_DURATION_S,
    dtype=None,
) -> Scenario:
    """Spheres sweeping through slowly moving arms whose targets are far apart.

    Targets: a small circle (0.05 m) per arm at (0.45, +-0.15, 0.25) in its base frame, on the
    side away from the other arm (~1 m apart), at `target_speed` [rad/s] (0: stationary).
    Obstacle slot i sweeps back and forth along world y (amplitude `sweep` [m], `obstacle_speed`
    [rad/s]) through arm i % 2's circle centre, 0.08 m above it (the hand) for slots 0-1 and
    0.25 m above it (wrist and forearm) for slots 2-3, so an unfiltered arm is hit every pass.
    """
    if not 0 <= n_obstacles <= MAX_OBSTACLES:
        raise ValueError(f"n_obstacles must be in [0, {MAX_OBSTACLES}], got {n_obstacles}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0 [m], got {radius}")
    frames = base_frames(robot)
    centre = np.array([[0.45, 0.15, 0.25], [0.45, -0.15, 0.25]])
    world = np.einsum("aij,aj->ai", frames[:, :3, :3], centre) + frames[:, :3, 3]
    slots = np.arange(n_obstacles)
    lift = np.where(slots < 2, 0.08, 0.25)[:, None] * np.array([0.0, 0.0, 1.0])
    axes = np.broadcast_to([[0.0, sweep, 0.0], [0.0, 0.0, 0.0]], (n_obstacles, 2, 3))
    obstacles = pad_obstacles(
        world[slots % 2] + lift, axes, [obstacle_speed] * n_obstacles,
        np.where(slots < 2, 0.0, math.pi), [radius] * n_obstacles,
    )  # fmt: skip
    return Scenario.create(
        dtype=_dtype(robot, dtype),
        ellipse_frame=frames,
        ellipse_centre=centre,
        ellipse_axes=[[0.05, 0.05], [0.05, 0.05]],
        ellipse_speed=[target_speed, target_speed],
        ellipse_phase=[0.0, 0.0],
        target_rot=np.stack([R_DOWN, R_DOWN]),
        q0=C.Q_HOME,
        duration_s=duration_s,
        **obstacles,
    )


# Keyword options of `randomized_scenario` besides key, robot and duration_s.
RANDOMIZED_OPTIONS = (*RANDOM_RANGES, "n_obstacles_range", "obstacles", "target_clearance",
                      "base_clearance", "start_clearance")  # fmt: skip

SCENARIOS: dict[str, Callable[..., Scenario]] = {
    "paper": paper_scenario,
    "randomized": randomized_scenario,
    "self_collision": self_collision_scenario,
    "obstacle": obstacle_scenario,
}


def make_scenario(name: str, key: jax.Array | None = None, robot=None, **kw) -> Scenario:
    """Builds the scenario called `name` (one of `SCENARIOS`); `kw` go to its constructor.

    `randomized` needs `key` and `robot`; the others are deterministic and ignore `key`.
    """
    if name not in SCENARIOS:
        raise ValueError(f"scenario name must be one of {sorted(SCENARIOS)}, got {name!r}")
    if name == "randomized":
        if key is None or robot is None:
            raise ValueError("scenario 'randomized' needs a PRNG key and a robot")
        return randomized_scenario(key, robot, **kw)
    return SCENARIOS[name](robot, **kw)
