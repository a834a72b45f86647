"""Names and fixed numbers of the dual-FR3 setup, in one place.

Every MJCF name the code looks up is built here, so that a rename in `assets/` is a one-line
change. Arm-local names (as written in `assets/fr3/fr3.xml`) get the `left/` or `right/` prefix
that `assets/fr3/dual_fr3.xml` gives each attached arm.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

PROJECT_ROOT = Path(__file__).resolve().parent.parent
ASSETS_DIR = PROJECT_ROOT / "assets"
FR3_XML = ASSETS_DIR / "fr3" / "fr3.xml"
DUAL_FR3_XML = ASSETS_DIR / "fr3" / "dual_fr3.xml"

ARMS: tuple[str, str] = ("left", "right")
N_ARM_JOINTS = 7
N_JOINTS = 2 * N_ARM_JOINTS  # q is (14,) = (left 7, right 7)

# Arm-local names (unprefixed), in kinematic order.
JOINTS = tuple(f"joint{i}" for i in range(1, N_ARM_JOINTS + 1))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
# Frames of one arm: 0 = link0 (base, fixed), 1..7 = link1..link7 (after joint i), 8 = hand.
LINK_BODIES = ("link0", *(f"link{i}" for i in range(1, N_ARM_JOINTS + 1)), "hand")
N_FRAMES = len(LINK_BODIES)
HAND_FRAME = N_FRAMES - 1
# Vendor self-collision capsules (FACTS 5a), each fixed to one frame.
CAPSULES = (
    "link0", "link1", "link2", "link3", "link4", "link5a", "link5b",
    "link6", "link7a", "link7b", "hand_a", "hand_b",
)  # fmt: skip
N_CAPSULES = len(CAPSULES)
# The frame of each capsule, and per frame its first and second capsule (the same one twice
# for a one-capsule link): a link's distance is min(d[first], d[second]).
CAPSULE_FRAMES = tuple(
    LINK_BODIES.index(n[:-1].rstrip("_") if n[-1] in "ab" else n) for n in CAPSULES
)
LINK_CAPSULES = (
    tuple(CAPSULE_FRAMES.index(f) for f in range(N_FRAMES)),
    tuple(len(CAPSULE_FRAMES) - 1 - CAPSULE_FRAMES[::-1].index(f) for f in range(N_FRAMES)),
)
# Per capsule pair (left i, right j, row-major: the self network's pair heads), the indices of
# its four endpoint distances among the 24 x 24 (row-major) keypoint distances of
# `distance.kinematic.self_features`, whose keypoints are the 12 capsule starts a, then the
# 12 ends b: [a_i a_j, a_i b_j, b_i a_j, b_i b_j].
PAIR_KEYPOINTS = tuple(
    tuple(left * 2 * N_CAPSULES + right for left in (i, N_CAPSULES + i)
          for right in (j, N_CAPSULES + j))
    for i in range(N_CAPSULES) for j in range(N_CAPSULES)
)  # fmt: skip
TCP_SITE = "tcp"
QD_MAX_NUMERIC = "qd_max"
ACTUATORS = tuple(f"actuator{i}" for i in range(1, N_ARM_JOINTS + 1))
FINGER_ACTUATOR = "actuator_fingers"

OBSTACLE_BODIES = ("obstacle_1", "obstacle_2")
OBSTACLE_RADIUS = 0.03  # [m], FACTS 6
TABLE_GEOM = "table"


def capsule_geom(name: str) -> str:
    """Arm-local geom name of a vendor capsule, e.g. `capsule_link5a`."""
    return f"capsule_{name}"


def prefixed(arm: str, name: str) -> str:
    """MJCF name of an arm-local element in the dual model, e.g. `left/joint3`."""
    if arm not in ARMS:
        raise ValueError(f"arm must be one of {ARMS}, got {arm!r}")
    return f"{arm}/{name}"


# The paper's start configuration, both arms (FACTS 6).
Q_HOME_ARM = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])
Q_HOME = np.concatenate([Q_HOME_ARM, Q_HOME_ARM])
FINGER_OPEN = 0.04  # [m] per finger

# Base of the right arm (arm 2) in the frame of the left arm (arm 1), as the reference code
# gives it (FACTS 6). Not exactly orthonormal: `gms_jax.robot` orthonormalises it.
T_LEFT_RIGHT_PAPER = np.array(
    [
        [0.999024, 0.041112, -0.016136, -0.292139],
        [-0.040765, 0.998942, 0.021275, -0.632678],
        [0.016994, -0.020597, 0.999643, -0.000218],
        [0.0, 0.0, 0.0, 1.0],
    ]
)

# `ArmModel` fields that define the geometry distance labels and networks are made for (hashed
# into `geometry_hash` of checkpoints and bundles).
GEOMETRY_FIELDS = ("base_pos", "base_rot", "body_pos", "body_rot", "joint_axis", "joint_anchor",
                   "tcp_pos", "capsule_a", "capsule_b", "capsule_radius")  # fmt: skip

R_CAP = 0.25  # [m] vicinity capsule radius of the paper's point filter (FACTS 5c)

# Constraint rows of the project's experiments (Table I, sweeps, tuning, the exported
# controller): per arm the ENV_ROWS capsules nearest the cloud, and the SELF_ROWS nearest
# capsule pairs. 4 env rows, not 3: with 3, two capsules tied for third swapped in and out of
# the rows from one infeasible step to the next and the step chattered between escaping each,
# so the arm stopped escaping (Table I scenario 758 of 1,000, 9 mm inside a sphere; 1,000 of
# 1,000 collision-free with 4 rows; docs/results.md, Table I).
ENV_ROWS = 4
SELF_ROWS = 4
