"""The MJX dual-arm scene: timing, servo gains and solver settings as config values.

Physics mode drives the FR3 position servos of `assets/fr3/dual_fr3.xml` towards the command
q_cmd = q_c + dq over `n_substeps` physics steps per control step (servo lag and accelerations
are real); kinematic mode sets q <- q_cmd and skips MuJoCo entirely (fast sweeps).

Tracking (`SimConfig.tracking`) models how the command reaches the joints:
- `interpolated` (default), the FR3's joint-position interface: the low-level 1 kHz loop ramps
  the reference linearly from q_c to q_cmd over the control period and feeds its velocity
  dq / control_dt forward. MuJoCo's position servo applies kp (ctrl - q) - kv qdot, so
  ctrl = q_ref + (kv / kp) qd_ref gives exactly kp (q_ref - q) + kv (qd_ref - qdot).
- `step`: the raw servo, ctrl = q_cmd held for the period and no feed-forward. With the FR3
  gains (kv / kp = 0.1 s, overdamped) the joints cover only about a quarter of dq per 40 Hz
  period; kept to show what an untuned position servo does.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass

import mujoco
import numpy as np

# mjx prints a line when its optional warp backend is absent; keep the job's output clean.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from gms_jax import constants as C
from gms_jax.checks import require
from gms_jax.robot import DualArm, dual_arm_from_mj, load_mj_model

MODES = ("physics", "kinematic")
TRACKING = ("interpolated", "step")
# FACTS 3: the stiff FR3 gains of the MJCF, and a softer set used for batched simulation.
GAINS = {
    "stiff": None,
    "soft": (np.array([1000.0] * 4 + [500.0] * 3), np.array([100.0] * 4 + [50.0] * 3)),
}


@dataclass(frozen=True)
class SimConfig:
    """Simulation timing and settings (static: they change shapes or compiled code).

    Attributes:
        mode: `physics` (MJX servo tracking) or `kinematic` (q <- q + dq).
        control_dt: control period [s]; the paper's text: 40 Hz (0.025), its code 50 Hz (0.02).
        physics_dt: MuJoCo timestep [s]; control_dt must be a whole multiple of it.
        gains: `stiff` (FACTS 3 simulation gains, the MJCF's) or `soft` (the batched set).
        tracking: `interpolated` (ramped reference with velocity feed-forward, the FR3's
            joint-position interface) or `step` (raw servo); see the module docstring.
        solver_iterations, ls_iterations: MuJoCo constraint solver budget (FACTS 3: 3 and 5).
    """

    mode: str = "physics"
    control_dt: float = 0.025
    physics_dt: float = 0.005
    gains: str = "stiff"
    tracking: str = "interpolated"
    solver_iterations: int = 3
    ls_iterations: int = 5

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"sim.mode must be one of {MODES}, got {self.mode!r}")
        if self.gains not in GAINS:
            raise ValueError(f"sim.gains must be one of {tuple(GAINS)}, got {self.gains!r}")
        if self.tracking not in TRACKING:
            raise ValueError(f"sim.tracking must be one of {TRACKING}, got {self.tracking!r}")
        require("sim", "> 0", control_dt=self.control_dt, physics_dt=self.physics_dt)
        ratio = self.control_dt / self.physics_dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"sim.control_dt ({self.control_dt}) must be a whole multiple of "
                f"sim.physics_dt ({self.physics_dt})"
            )
        require("sim", ">= 1", solver_iterations=self.solver_iterations,
                ls_iterations=self.ls_iterations)  # fmt: skip

    @property
    def n_substeps(self) -> int:
        return round(self.control_dt / self.physics_dt)


@dataclass(frozen=True)
class Scene:
    """A compiled scene: C MuJoCo model, its MJX copy, the `DualArm` and the index maps.

    Attributes:
        cfg: the `SimConfig`.
        mj_model: C MuJoCo model (for reference kinematics, rendering, the real-time loop).
        mjx_model: the MJX model (None in kinematic mode).
        robot: the `DualArm` built from the same model.
        ctrl_arm: (14,) actuator indices of the arm servos (left 7, right 7).
        ctrl_fingers: (2,) actuator indices of the finger servos.
        feedforward: (14,) kv / kp of the arm servos [s] (velocity feed-forward offset).
        mocap: (n_obstacles,) mocap indices of the obstacle bodies.
    """

    cfg: SimConfig
    mj_model: mujoco.MjModel
    mjx_model: object
    robot: DualArm
    ctrl_arm: np.ndarray
    ctrl_fingers: np.ndarray
    feedforward: np.ndarray
    mocap: np.ndarray


def make_scene(cfg: SimConfig = SimConfig(), right_base=None, dtype=None) -> Scene:
    """Builds the scene of `assets/fr3/dual_fr3.xml` with the settings of `cfg`."""
    m = load_mj_model(right_base=right_base)
    m.opt.timestep = cfg.physics_dt
    m.opt.iterations = cfg.solver_iterations
    m.opt.ls_iterations = cfg.ls_iterations
    ctrl_arm = np.array([m.actuator(C.prefixed(a, act)).id for a in C.ARMS for act in C.ACTUATORS])
    gains = GAINS[cfg.gains]
    if gains is not None:
        kp, kv = gains
        for i, act in enumerate(ctrl_arm):
            # MuJoCo position servo: force = kp (ctrl - q) - kv qdot.
            m.actuator_gainprm[act, 0] = kp[i % 7]
            m.actuator_biasprm[act, 1:3] = (-kp[i % 7], -kv[i % 7])
    ctrl_fingers = np.array([m.actuator(C.prefixed(a, C.FINGER_ACTUATOR)).id for a in C.ARMS])
    feedforward = m.actuator_biasprm[ctrl_arm, 2] / m.actuator_biasprm[ctrl_arm, 1]  # kv / kp
    mocap = np.array([m.body_mocapid[m.body(b).id] for b in C.OBSTACLE_BODIES])
    mjx_model = mjx.put_model(m) if cfg.mode == "physics" else None
    robot = dual_arm_from_mj(m, dtype)
    return Scene(cfg, m, mjx_model, robot, ctrl_arm, ctrl_fingers, feedforward, mocap)
