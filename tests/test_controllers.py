"""The safety filter's assembly, controllers and baselines on the real robot geometry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gms_jax import constants as C
from gms_jax import robot as R
from gms_jax.control import solver
from gms_jax.control.controllers import METHODS, Controller, Observation
from gms_jax.control.params import QPParams
from gms_jax.control.problem import (
    assemble,
    barrier_rows,
    evaluate_distances,
    joint_box,
    task_increment,
)
from gms_jax.control.slsqp import slsqp_qp
from gms_jax.geometry import ExactCapsuleDistance, d_env
from gms_jax.pipeline.geometry_stage import fibonacci_sphere
from gms_jax.robot import rotation_error

ATOL_SLSQP = 1e-6  # SLSQP at ftol 1e-14 converges to ~1e-8 on these 14-variable QPs
N_POINTS = 32


@pytest.fixture(scope="module")
def model(robot):
    return ExactCapsuleDistance(robot)


def _obs(robot, q, sphere_centre, target_offset=(0.0, 0.0, 0.0), q_de=None):
    p, r = R.tcp_pose(robot, q)
    pts = jnp.asarray(fibonacci_sphere(N_POINTS, np.asarray(sphere_centre), C.OBSTACLE_RADIUS))
    return Observation(
        q=q, q_de=q if q_de is None else q_de, target_pos=p + jnp.asarray(target_offset),
        target_rot=r, points=pts, mask=jnp.ones(N_POINTS, bool),
    )  # fmt: skip


@pytest.fixture(scope="module")
def steps(robot, model):
    """Jitted step per method (compiled once per module)."""
    return {m: (Controller(robot=robot, distance=model, method=m),) for m in METHODS}


@pytest.fixture(scope="module")
def jitted(steps):
    return {m: jax.jit(c.step) for m, (c,) in steps.items()}


def test_params_validation_names_the_field():
    for field, value in [("alpha", 0.0), ("lambda_env", -0.1), ("mu_self", 0.0), ("cbf_k", 1.5)]:
        with pytest.raises(ValueError, match=f"QPParams.{field}"):
            QPParams.create(**{field: value})
    with pytest.raises(ValueError, match=r"QPParams\.dq_min"):
        QPParams.create(dq_min=0.02)  # lower bound above the upper bound / hold infeasible
    with pytest.raises(ValueError, match=r"shape \(14,\)"):
        QPParams.create(q_diag=np.ones(7))
    with pytest.raises(ValueError, match="unknown QPParams"):
        QPParams.create(lamda_env=0.1)
    p = QPParams.create(q_diag=2.0)
    assert p.q_diag.shape == (14,) and float(p.q_diag[3]) == 2.0
    with pytest.raises(ValueError, match=r"Controller\.method"):
        Controller(robot=None, distance=None, method="nope")


def test_objective_matches_the_papers_formula(robot, random_q):
    params = QPParams.create(q_diag=np.linspace(0.5, 2.0, 14))
    rng = np.random.default_rng(0)
    q, q_de = jnp.asarray(random_q[0]), jnp.asarray(random_q[1])
    dq_task = jnp.asarray(rng.normal(size=14) * 0.01)
    rows = (jnp.zeros((3, 14)), jnp.zeros(3), jnp.zeros(3, bool))
    prob = assemble(robot, params, q, q_de, dq_task, rows)

    def paper(dq):
        task = 0.5 * params.alpha * jnp.sum((dq - dq_task) ** 2)
        joint = 0.5 * params.beta * jnp.sum((dq + q - q_de) ** 2)
        return task + joint + dq @ (params.q_diag * dq)

    def ours(dq):
        return 0.5 * dq @ (prob.h * dq) + prob.g @ dq

    for _ in range(5):
        x, y = jnp.asarray(rng.normal(size=(2, 14)) * 0.01)
        # Equal up to a constant: compare differences.
        assert float(paper(x) - paper(y)) == pytest.approx(float(ours(x) - ours(y)), abs=1e-12)


def test_task_increment_moves_the_tcp_towards_the_target(robot):
    params = QPParams.create(task_clip=1.0)
    q = jnp.asarray(C.Q_HOME)
    p, r = R.tcp_pose(robot, q)
    offset = jnp.array([[0.004, -0.003, 0.002], [-0.002, 0.0, 0.003]])
    dq = task_increment(robot, params, q, p + offset, r)
    p_new, r_new = R.tcp_pose(robot, q + dq)
    # Damped least squares: most of the (small) error is removed in one step, orientation kept.
    assert np.all(
        np.linalg.norm(p_new - (p + offset), axis=1) < 0.1 * np.linalg.norm(offset, axis=1)
    )
    assert np.all(np.linalg.norm(jax.vmap(rotation_error)(r, r_new), axis=1) < 1e-3)
    clipped = task_increment(robot, QPParams.create(), q, p + 10 * offset, r)
    assert float(jnp.max(jnp.abs(clipped))) == pytest.approx(0.01)


def test_rotation_error_is_axis_angle():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    for angle in (1e-12, 0.3, 2.5):
        rot = R.kinematics.axis_angle_to_rot(jnp.asarray(axis), angle)
        np.testing.assert_allclose(rotation_error(rot, jnp.eye(3)), angle * axis, atol=1e-9)


def test_joint_box_recovers_from_outside_the_limits(robot):
    params = QPParams.create()
    q = jnp.asarray(C.Q_HOME).at[3].set(0.3)  # joint 4 max is -0.1518: 0.45 rad too high
    lo, hi = joint_box(robot, params, q)
    assert float(lo[3]) == pytest.approx(-0.01) and float(hi[3]) == pytest.approx(-0.01)
    assert np.all(np.asarray(lo) <= np.asarray(hi))


def test_qp_matches_slsqp_on_robot_instances(robot, model, random_q):
    """Assembled barrier QPs at random states: our solver == SciPy SLSQP (tight).

    A 0.1 rad box: with the paper's 0.01 rad most rows below ~0.93 lambda are infeasible
    (ln(d / lambda) outweighs what grad . dq can reach), and SLSQP has no least-violation answer.
    """
    params = QPParams.create(dq_min=-0.1, dq_max=0.1, task_clip=0.1)
    rng = np.random.default_rng(1)

    @jax.jit
    def build(q, q_de, pts):
        dist = evaluate_distances(model, q, pts, jnp.ones(pts.shape[0], bool))
        dq_task = task_increment(robot, params, q, *R.tcp_pose(robot, q_de))
        prob = assemble(robot, params, q, q_de, dq_task, barrier_rows(params, dist))
        sol = solver.solve_box_qp(prob.h, prob.g, prob.A, prob.b, prob.lo, prob.hi, prob.row_mask)
        return prob, sol

    compared = 0
    for i in range(100):
        q = jnp.asarray(random_q[400 + i])
        q_de = q + jnp.asarray(rng.normal(size=14) * 0.05)
        p, _ = R.tcp_pose(robot, q)
        direction = rng.normal(size=3)
        centre = np.asarray(p[i % 2]) + direction / np.linalg.norm(direction) * rng.uniform(
            0.12, 0.25
        )
        prob, sol = build(q, q_de, jnp.asarray(fibonacci_sphere(16, centre, 0.03)))
        if int(sol.status) != solver.SOLVED:
            continue  # infeasible rows: SLSQP has no least-violation semantics to compare
        ref = slsqp_qp(prob, maxiter=500, ftol=1e-14)
        np.testing.assert_allclose(sol.x, ref, atol=ATOL_SLSQP)
        compared += 1
    assert compared >= 30


@pytest.mark.parametrize("method", METHODS)
def test_each_method_steps_without_nan(robot, jitted, steps, method):
    q = jnp.asarray(C.Q_HOME)
    p, _ = R.tcp_pose(robot, q)
    obs = _obs(robot, q, p[0] + jnp.array([0.0, 0.0, -0.10]))  # sphere 5 cm under the hand
    (ctrl,) = steps[method]
    state = ctrl.init()
    d_first = None
    for _ in range(12):
        dq, (state, info) = jitted[method](QPParams.create(), state, obs)
        assert np.all(np.isfinite(dq)) and np.all(np.abs(dq) <= 0.01 + 1e-12)
        d_first = float(info.d[0]) if d_first is None else d_first
        obs = obs.replace(q=obs.q + dq)
    d_last = float(d_env(robot, obs.q, obs.points).d[0])
    if method == "unfiltered":
        assert d_last == pytest.approx(d_first, abs=1e-9)  # target = current pose: no motion
    else:
        assert d_last > d_first + 0.02, (method, d_first, d_last)  # pushed away from the sphere
    if method in ("log_barrier_qp", "cbf_qp"):
        assert d_last > 0.09  # recovered to (about) lambda = 0.1 m within 12 steps


def test_multi_row_controller_keeps_every_nearby_capsule_safe(robot, model):
    """env_rows / self_rows > 1: one row per nearby capsule (pair); every row holds, the first
    rows equal the single-row controller's, and a model without per-part rows is refused;
    likewise with opposed_rows."""
    ctrl = Controller(robot=robot, distance=model, barrier="log", env_rows=3, self_rows=4)
    q = jnp.asarray(C.Q_HOME)
    p, _ = R.tcp_pose(robot, q)
    # The hand is pulled 5 cm towards a sphere 10.4 cm away (as in the SQP test below).
    obs = _obs(robot, q, p[0] + jnp.array([0.0, 0.0, -0.15]), target_offset=(0.0, 0.0, -0.05))
    params = QPParams.create(task_clip=0.05, dq_min=-0.05, dq_max=0.05)
    dq, (state, info) = jax.jit(ctrl.step)(params, ctrl.init(), obs)
    assert state.y.shape == (10,) and info.d.shape == (10,) and info.active.shape == (10,)
    assert int(info.status) == solver.SOLVED and float(jnp.abs(dq).max()) > 0.01
    assert np.all(np.asarray(info.slack)[np.asarray(info.active)] >= -1e-9)
    assert float(np.min(info.slack[:3])) < 1e-6  # a hand row binds
    single = Controller(robot=robot, distance=model, barrier="log")
    _, (_, info1) = jax.jit(single.step)(params, single.init(), obs)
    np.testing.assert_allclose(
        np.asarray(info.d)[[0, 3, 6]], info1.d, atol=1e-12
    )  # left, right, self

    class MinOnly:  # a DistanceModel with only the per-arm minimum (like a scalar network)
        d_env, d_self = model.d_env, model.d_self

    with pytest.raises(ValueError, match="env_rows=1"):
        Controller(robot=robot, distance=MinOnly(), env_rows=2).step(
            QPParams.create(), ctrl.init(), obs
        )
    # opposed_rows: 3 more env rows per arm (each capsule's other side), after the first 3.
    opp = Controller(robot=robot, distance=model, barrier="log", env_rows=3, self_rows=4,
                     opposed_rows=True)  # fmt: skip
    _, (state2, info2) = jax.jit(opp.step)(params, opp.init(), obs)
    assert state2.y.shape == (16,) and info2.d.shape == (16,)
    d, d2 = np.asarray(info.d), np.asarray(info2.d)
    np.testing.assert_allclose(d2[[0, 1, 2, 6, 7, 8, 12, 13, 14, 15]], d, atol=1e-12)
    assert np.all(np.asarray(info2.slack)[np.asarray(info2.active)] >= -1e-9)
    with pytest.raises(ValueError, match="no opposed env rows"):
        Controller(robot=robot, distance=MinOnly(), opposed_rows=True).step(
            QPParams.create(), ctrl.init(), obs
        )


def test_sqp_mode_and_bad_input(robot, model):
    ctrl = Controller(robot=robot, distance=model, mode="sqp", sqp_iters=4, barrier="log")
    step = jax.jit(ctrl.step)
    q = jnp.asarray(C.Q_HOME)
    p, _ = R.tcp_pose(robot, q)
    # The hand is pulled 5 cm towards a sphere 10.4 cm away, with a 0.05 rad box so that it
    # could get there: the row binds at d = lambda.
    obs = _obs(robot, q, p[0] + jnp.array([0.0, 0.0, -0.15]), target_offset=(0.0, 0.0, -0.05))
    params = QPParams.create(task_clip=0.05, dq_min=-0.05, dq_max=0.05)
    lin = Controller(robot=robot, distance=model, barrier="log")
    dq_lin, _ = jax.jit(lin.step)(params, lin.init(), obs)
    dq, (_, info) = step(params, ctrl.init(), obs)
    assert int(info.status) == solver.SOLVED
    # SQP converges to the nonlinear row ln(d(q + dq) / lambda) >= 0, held with equality.
    ln_sqp = float(jnp.log(d_env(robot, q + dq, obs.points).d[0] / 0.1))
    ln_lin = float(jnp.log(d_env(robot, q + dq_lin, obs.points).d[0] / 0.1))
    assert abs(ln_sqp) < 1e-6 < abs(ln_lin)
    bad_inputs = (
        obs.replace(q=q.at[2].set(jnp.nan)),
        obs.replace(target_pos=obs.target_pos.at[0, 0].set(jnp.inf)),
        obs.replace(q_de=q.at[0].set(jnp.nan)),
    )
    for bad in bad_inputs:
        dq, (state, info) = step(QPParams.create(), ctrl.init(), bad)
        assert not np.asarray(dq).any() and int(info.status) == solver.INVALID_INPUT
        assert np.all(np.isfinite(state.y))
    # NaN points are masked, not a failure; an empty cloud leaves only the self row.
    dq, (_, info) = step(QPParams.create(), ctrl.init(), obs.replace(points=obs.points * jnp.nan))
    assert int(info.status) == solver.SOLVED and np.all(np.isinf(info.d[:2]))


def test_dq_is_differentiable_in_the_parameters(robot, model):
    """d(dq)/d(alpha, beta, lambda, mu) by autodiff == central differences (float64)."""
    ctrl = Controller(robot=robot, distance=model, barrier="log")  # binds 4 mm closer
    q = jnp.asarray(C.Q_HOME)
    p, _ = R.tcp_pose(robot, q)
    # Sphere 10.4 cm under the left hand (d just above lambda) and a target that pulls the hand
    # towards it: the left env row is active and feasible; q_de pulls the right arm.
    obs = _obs(robot, q, p[0] + jnp.array([0.0, 0.0, -0.15]), target_offset=(0.0, 0.0, -0.05),
               q_de=q + 0.005)  # fmt: skip

    # A 0.05 rad box, so the row can bind (with 0.01 rad it would be infeasible or slack).
    box = QPParams.create(task_clip=0.05, dq_min=-0.05, dq_max=0.05)

    def dq_of(alpha, beta, lam, mu):
        params = box.replace(alpha=alpha, beta=beta, lambda_env=lam, mu_self=mu)
        dq, (_, info) = ctrl.step(params, ctrl.init(), obs)
        return dq, info

    base = (jnp.float64(5.0), jnp.float64(1.0), jnp.float64(0.1), jnp.float64(0.1))
    _, info = jax.jit(dq_of)(*base)
    assert bool(info.active[0]) and float(info.slack[0]) == pytest.approx(0.0, abs=1e-9)
    jac = jax.jit(jax.jacfwd(lambda *a: dq_of(*a)[0], argnums=(0, 1, 2, 3)))(*base)
    f = jax.jit(lambda *a: dq_of(*a)[0])
    for k, name in enumerate(("alpha", "beta", "lambda", "mu")):
        h = 1e-6 * float(base[k])
        plus = [*base]
        minus = [*base]
        plus[k], minus[k] = base[k] + h, base[k] - h
        fd = (f(*plus) - f(*minus)) / (2 * h)
        np.testing.assert_allclose(jac[k], fd, atol=1e-7, err_msg=name)
    assert np.abs(jac[2]).max() > 1e-3  # lambda really moves dq here (the row is active)
