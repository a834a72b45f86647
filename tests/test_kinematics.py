"""Kinematics of the dual FR3 against C MuJoCo on the project's own MJCF, and finite differences."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gms_jax import constants as C
from gms_jax import robot as R

ATOL_F64 = 1e-9  # float64 FK: a chain of 8 rigid transforms, errors ~1e-15 in practice
ATOL_F32 = 1e-5  # float32 FK over 8 transforms at ~1 m lever arms (eps 1.2e-7 x ~30 ops)
ATOL_FD = 1e-6  # central differences, step 1e-6 rad, float64 (truncation ~h^2, rounding ~eps/h)


def _mujoco_reference(m, robot, qs):
    """Body positions/rotations, TCP, hinge anchors and site Jacobians from C MuJoCo."""
    d = mujoco.MjData(m)
    bodies = [[m.body(C.prefixed(a, b)).id for b in C.LINK_BODIES] for a in C.ARMS]
    sites = [m.site(C.prefixed(a, C.TCP_SITE)).id for a in C.ARMS]
    joints = [[m.joint(C.prefixed(a, j)).id for j in C.JOINTS] for a in C.ARMS]
    out = {k: [] for k in ("pos", "rot", "tcp", "tcp_rot", "jac", "anchor")}
    for q in qs:
        d.qpos[:] = m.qpos0
        d.qpos[list(robot.qpos_adr)] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        out["pos"].append([d.xpos[b] for b in bodies])
        out["rot"].append([d.xmat[b].reshape(len(b), 3, 3) for b in bodies])
        out["tcp"].append(d.site_xpos[sites])
        out["tcp_rot"].append(d.site_xmat[sites].reshape(2, 3, 3))
        out["anchor"].append([d.xanchor[j] for j in joints])
        jac = []
        for a, s in enumerate(sites):
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, jp, jr, s)
            cols = list(robot.dof_adr[7 * a : 7 * a + 7])
            jac.append(np.concatenate([jp[:, cols], jr[:, cols]]))
        out["jac"].append(jac)
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def reference(mj_model, robot, random_q):
    return _mujoco_reference(mj_model, robot, random_q)


@pytest.fixture(scope="module")
def batched():
    def kin(robot, q):
        frames = R.fk(robot, q)
        p, r = R.tcp_pose(robot, q)
        _, anchors = jax.vmap(R.arm_joint_axes)(robot.arms, frames)
        return frames, p, r, R.jacobian(robot, q), anchors

    return jax.jit(jax.vmap(kin, in_axes=(None, 0)))


def test_fk_matches_mujoco_float64(robot, random_q, reference, batched):
    frames, p, r, jac, anchors = batched(robot, jnp.asarray(random_q))
    np.testing.assert_allclose(frames.pos, reference["pos"], atol=ATOL_F64, rtol=0)
    np.testing.assert_allclose(frames.rot, reference["rot"], atol=ATOL_F64, rtol=0)
    np.testing.assert_allclose(p, reference["tcp"], atol=ATOL_F64, rtol=0)
    np.testing.assert_allclose(r, reference["tcp_rot"], atol=ATOL_F64, rtol=0)
    np.testing.assert_allclose(anchors, reference["anchor"], atol=ATOL_F64, rtol=0)
    np.testing.assert_allclose(jac, reference["jac"], atol=ATOL_F64, rtol=0)


def test_fk_matches_mujoco_float32(robot32, random_q, reference, batched):
    frames, p, _, jac, _ = batched(robot32, jnp.asarray(random_q, jnp.float32))
    assert frames.pos.dtype == jnp.float32 and jac.dtype == jnp.float32
    np.testing.assert_allclose(frames.pos, reference["pos"], atol=ATOL_F32, rtol=0)
    np.testing.assert_allclose(p, reference["tcp"], atol=ATOL_F32, rtol=0)
    np.testing.assert_allclose(jac, reference["jac"], atol=ATOL_F32, rtol=0)


def test_home_tcp_is_the_known_franka_ready_pose(robot):
    # With the hand TCP (0.1034 m past the hand frame), the paper's start pose puts the TCP at
    # (0.307, 0, 0.487) above the base, pointing down: a well-known Franka figure.
    p, r = R.tcp_pose(robot, jnp.asarray(C.Q_HOME))
    np.testing.assert_allclose(p[0], [0.30689, 0.0, 0.48688], atol=1e-5)
    np.testing.assert_allclose(r[0][:, 2], [0.0, 0.0, -1.0], atol=1e-9)


def test_jacobian_matches_finite_differences(robot, random_q):
    tcp = jax.jit(lambda q: R.tcp_pose(robot, q))

    for q in random_q[:20]:
        jac = np.asarray(R.jacobian(robot, q))
        _, r0 = tcp(q)
        for j in range(14):
            arm, col = divmod(j, 7)
            h = np.zeros(14)
            h[j] = 1e-6
            (pp, rp), (pm, rm) = tcp(q + h), tcp(q - h)
            dp = (pp - pm)[arm] / 2e-6
            dr = ((rp - rm)[arm] / 2e-6) @ np.asarray(r0[arm]).T  # skew(omega)
            omega = np.array([dr[2, 1], dr[0, 2], dr[1, 0]])
            np.testing.assert_allclose(jac[arm, :3, col], dp, atol=ATOL_FD)
            np.testing.assert_allclose(jac[arm, 3:, col], omega, atol=ATOL_FD)
            other = 1 - arm
            np.testing.assert_allclose((pp - pm)[other], 0.0, atol=1e-12)


def test_jacobian_block_layout(robot, random_q):
    q = random_q[0]
    block = np.asarray(R.jacobian_block(robot, q))
    jac = np.asarray(R.jacobian(robot, q))
    assert block.shape == (12, 14)
    np.testing.assert_array_equal(block[:6, :7], jac[0])
    np.testing.assert_array_equal(block[6:, 7:], jac[1])
    assert not block[:6, 7:].any() and not block[6:, :7].any()


def test_capsules_world_match_mujoco_geoms(mj_model, robot, random_q):
    d = mujoco.MjData(mj_model)
    for q in random_q[:10]:
        d.qpos[list(robot.qpos_adr)] = q
        mujoco.mj_kinematics(mj_model, d)
        caps = R.capsules_world(robot, q)
        for a, arm in enumerate(C.ARMS):
            for k, name in enumerate(C.CAPSULES):
                g = mj_model.geom(C.prefixed(arm, C.capsule_geom(name))).id
                half = d.geom_xmat[g].reshape(3, 3)[:, 2] * mj_model.geom_size[g][1]
                np.testing.assert_allclose(caps.a[a, k], d.geom_xpos[g] - half, atol=ATOL_F64)
                np.testing.assert_allclose(caps.b[a, k], d.geom_xpos[g] + half, atol=ATOL_F64)
                assert caps.radius[a, k] == pytest.approx(mj_model.geom_size[g][0])


def test_vicinity_segments_join_joint_centres(robot, random_q):
    q = random_q[3]
    a, b = R.vicinity_segments(robot, q)
    assert a.shape == b.shape == (2, 8, 3)
    np.testing.assert_allclose(
        a[:, 1:], b[:, :-1]
    )  # a chain: each segment starts where the last ended
    frames = R.fk(robot, q)
    np.testing.assert_allclose(a[:, 0], frames.pos[:, 0])
    np.testing.assert_allclose(b[:, -1], R.tcp_pose(robot, q)[0])
    lengths = np.linalg.norm(np.asarray(b - a), axis=-1)
    # FR3 link lengths between joint centres: 0.333, 0, 0.316, 0.0825, |(-0.0825, 0.384)|, 0, 0.088
    expected = [0.333, 0.0, 0.316, 0.0825, np.hypot(0.0825, 0.384), 0.0, 0.088]
    np.testing.assert_allclose(lengths[:, :7], np.tile(expected, (2, 1)), atol=1e-9)


def test_base_transform_is_the_papers_and_configurable(robot):
    T = C.T_LEFT_RIGHT_PAPER
    np.testing.assert_allclose(robot.arms.base_pos[1], T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(robot.arms.base_rot[1], T[:3, :3], atol=1e-6)  # orthonormalised
    np.testing.assert_allclose(robot.arms.base_pos[0], 0.0)
    T2 = np.eye(4)
    T2[:3, 3] = (0.0, -0.8, 0.05)
    moved = R.load_dual_arm(right_base=T2, dtype=np.float64)
    np.testing.assert_allclose(moved.arms.base_pos[1], T2[:3, 3], atol=1e-12)
    np.testing.assert_allclose(moved.arms.base_rot[1], np.eye(3), atol=1e-12)
    assert R.geometry_hash(moved) != R.geometry_hash(robot)
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        R.load_dual_arm(right_base=np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = -1.0  # a reflection
    with pytest.raises(ValueError, match="rotation"):
        R.load_dual_arm(right_base=bad)


def test_model_facts(robot, mj_model):
    np.testing.assert_allclose(
        robot.q_min[:7], [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]
    )
    np.testing.assert_allclose(robot.qd_max[7:], [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
    assert robot.arms.capsule_frame == (0, 1, 2, 3, 4, 5, 5, 6, 7, 7, 8, 8)
    assert mj_model.nu == 16 and mj_model.nmocap == 2
    for name in C.OBSTACLE_BODIES:
        assert mj_model.body_mocapid[mj_model.body(name).id] >= 0
        g = mj_model.geom(name).id
        assert mj_model.geom_size[g][0] == pytest.approx(C.OBSTACLE_RADIUS)


def test_bad_q_shapes_and_limit_report(robot):
    with pytest.raises(ValueError, match=r"\(14,\)"):
        R.fk(robot, jnp.zeros(7))
    with pytest.raises(ValueError, match=r"\(14,\)"):
        R.jacobian(robot, jnp.zeros((2, 14)))
    with pytest.raises(ValueError, match="floating"):
        R.fk(robot, jnp.zeros(14, jnp.int32))
    q = jnp.asarray(C.Q_HOME).at[3].set(0.5).at[8].set(-2.0)  # joint 4 above -0.1518, joint 2 below
    viol = np.asarray(R.joint_limit_violation(robot, q))
    assert viol[3] == pytest.approx(0.5 + 0.1518) and viol[8] == pytest.approx(2.0 - 1.7837)
    assert np.count_nonzero(viol) == 2
    assert np.all(np.isfinite(np.asarray(R.fk(robot, q).pos)))  # still evaluated
