"""`solve_box_qp` for a batch, its Newton loop in one Pallas kernel (a GPU's batched solve).

Under `jax.vmap`, `solver.solve_box_qp` is a while loop of XLA kernels: each iteration launches
the dual point's, the direction's and the line search's kernels over the whole batch, whose
(m, n) / (n,) minor axes bind their memory access, and the loop's condition goes back to the
host every iteration (on an H200 at 131,072 problems ~0.27 ms an iteration, ~0.8 ms outside the
loop: docs/results.md). Here one kernel runs the whole loop: a GPU thread holds one problem, its
n-vectors as n registers and its (m, n) rows as m n, so every sum over n or m is a chain of
adds in that thread (no reduction across threads, no shared memory) and the loop runs until the
slowest problem of a block of `block` problems has converged, each problem's iterate frozen
once its own has (as under vmap).

The algorithm is `solver`'s step for step (the same dual point, projected Newton direction by
`solver._gauss_jordan` and exact line search over the 2n + 2 breakpoints), written on lists of
per-problem values instead of arrays; sums over n run in index order, so the iterates agree with
`solver`'s to the dtype's rounding (tests/test_pallas_qp.py). The kernel returns the last
multipliers and the iteration counts; the dual point there, x with its implicit derivative, the
diagnostics and the status are `solver`'s functions on them (vmapped XLA), so the solution's
semantics are `solve_box_qp`'s: same statuses, same L1 least-violation rule, same hold on
invalid input, same derivatives.

The function takes the batch explicitly, against the rule of writing for one problem and
vmapping outside: the kernel must see the batch (under vmap a `pallas_call` would get a program
of one problem). On a CPU it is the vmapped `solve_box_qp`, and its kernel runs in Pallas'
interpreter where asked (`interpret=True`, the tests); it is meant for GPUs, where Pallas lowers
it through Triton (~55 s of compile for each batch shape).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from gms_jax.control import solver as S

BLOCK = 128  # problems per kernel program (one per thread: 4 warps)


def solve_box_qp_batch(
    h,
    g,
    A,
    b,
    lo,
    hi,
    row_mask=None,
    *,
    max_iter=20,
    tol=None,
    penalty=None,
    y_init=None,
    block=BLOCK,
    interpret=None,
) -> S.QPSolution:
    """`jax.vmap(solver.solve_box_qp)` with the Newton loop in one Pallas kernel.

    Args:
        h, g, lo, hi: (N, n); A: (N, m, n); b: (N, m); row_mask, y_init: optional (N, m).
        max_iter, tol, penalty: as `solve_box_qp` (one value for the batch).
        block: problems per kernel program, a power of two (a GPU thread each).
        interpret: True runs the kernel in Pallas' interpreter (any backend: the tests),
            False lowers it for the GPU; None (default): the kernel on a GPU backend, else
            the vmapped `solve_box_qp` (the same solutions, without the interpreter's cost).

    Returns:
        QPSolution with a leading batch axis on every field, as the vmapped `solve_box_qp`.
    """
    S._check_static(max_iter, tol)
    if not (isinstance(block, int) and block > 0 and block & (block - 1) == 0):
        raise ValueError(f"block must be a positive power of two, got {block!r}")
    A = jnp.asarray(A)
    if A.ndim != 3:
        raise ValueError(f"A must be (N, m, n), got shape {A.shape}")
    # the optional arguments that are given, batched like the others
    given = {k: v for k, v in (("row_mask", row_mask), ("y_init", y_init)) if v is not None}
    if interpret is None and jax.default_backend() != "gpu":

        def one(h, g, A, b, lo, hi, given):
            return S.solve_box_qp(h, g, A, b, lo, hi, given.get("row_mask"), max_iter=max_iter,
                                  tol=tol, penalty=penalty, y_init=given.get("y_init"))  # fmt: skip

        return jax.vmap(one)(h, g, A, b, lo, hi, given)

    def prepare(h, g, A, b, lo, hi, given):
        out = S._prepare(h, g, A, b, lo, hi, given.get("row_mask"), given.get("y_init"), tol,
                         penalty)  # fmt: skip
        return out[:-1]  # (the tolerance is the batch's: below)

    data, valid, x_hold, rho, y0 = jax.vmap(prepare)(h, g, A, b, lo, hi, given)
    tol = S._default_tol(data[0].dtype, tol)
    stop = jax.lax.stop_gradient
    y, k = _newton(*(stop(v) for v in (*data, rho, y0)), max_iter=max_iter, tol=tol,
                   block=block, interpret=interpret)  # fmt: skip

    def finish(k, y, data, valid, x_hold, rho):
        """`solve_box_qp`'s end: the dual point at the kernel's last multipliers, then x, y,
        the diagnostics and the status."""
        h, g, A, b, lo, hi = data
        box_abs = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
        s = S._dual_point(y, *(stop(v) for v in (h, g, A, b, lo, hi, rho)), stop(box_abs))
        return S._finish(k, s, data, valid, x_hold, rho, tol)

    return jax.vmap(finish)(k, y, data, valid, x_hold, rho)


def _newton(h, g, A, b, lo, hi, rho, y0, *, max_iter, tol, block, interpret):
    """The kernel on a batch: final multipliers (N, m) and iterations (N,) int32."""
    N, m, n = A.shape
    dtype = h.dtype
    eps, _ = S._regularisation(h)
    tau = jax.vmap(S._tau)(h, A)
    # one array (G, rows, block): G blocks of `block` problems, a problem's entries a column of
    # 4n + mn + 2m + 2 rows in the order `_kernel` takes them
    cols = [h, g, lo, hi, A.reshape(N, m * n), b, rho[:, None], tau[:, None], y0]
    packed = jnp.concatenate([c.astype(dtype) for c in cols], axis=1)
    pad = -N % block
    if pad:  # trivial problems: y = 0 is optimal (every row holds with slack), 0 iterations
        trivial = [jnp.ones(n), jnp.zeros(n), -jnp.ones(n), jnp.ones(n), jnp.zeros(m * n),
                   -jnp.ones(m), jnp.ones(2), jnp.zeros(m)]  # fmt: skip
        filler = jnp.broadcast_to(jnp.concatenate(trivial).astype(dtype), (pad, packed.shape[1]))
        packed = jnp.concatenate([packed, filler])
    G = (N + pad) // block
    packed = packed.reshape(G, block, -1).transpose(0, 2, 1)
    kernel = functools.partial(_kernel, m=m, n=n, max_iter=max_iter, tol=float(tol),
                               eps=float(eps))  # fmt: skip

    def spec(rows):
        return pl.BlockSpec((None, rows, block), lambda i: (i, 0, 0))

    y, k, _ = pl.pallas_call(
        kernel,
        grid=(G,),
        in_specs=[spec(packed.shape[1])],
        out_specs=[spec(m), spec(1), spec(2 * n)],
        out_shape=[
            jax.ShapeDtypeStruct((G, m, block), dtype),
            jax.ShapeDtypeStruct((G, 1, block), jnp.int32),
            jax.ShapeDtypeStruct((G, 2 * n, block), dtype),
        ],  # scratch: breakpoints
        interpret=interpret,
        **_compiler_params(block, interpret),
    )(packed)
    return y.transpose(0, 2, 1).reshape(-1, m)[:N], k.reshape(-1)[:N]


def _compiler_params(block: int, interpret: bool) -> dict:
    """One warp per 32 problems (a thread each) on a GPU."""
    if interpret:
        return {}
    from jax.experimental.pallas import triton as plgpu

    return {"compiler_params": plgpu.CompilerParams(num_warps=max(1, block // 32), num_stages=1)}


# --- the kernel: one problem per thread, every value a (block,) vector ---------------------


def _kernel(p_ref, y_ref, k_ref, t_ref, *, m, n, max_iter, tol, eps):
    """One block: p_ref (rows, block) the packed problems (`_newton`); writes the last
    multipliers y_ref (m, block) and the iterations k_ref (1, block); t_ref (2n, block) is the
    line search's scratch."""
    rows = iter(range(4 * n + m * n + 2 * m + 2))

    def take(count):
        return [p_ref[next(rows), :] for _ in range(count)]

    h, g, lo, hi = take(n), take(n), take(n), take(n)
    A = [take(n) for _ in range(m)]
    b, (rho, tau), y0 = take(m), take(2), take(m)
    box_abs = [jnp.maximum(jnp.abs(lo[j]), jnp.abs(hi[j])) for j in range(n)]
    data = (h, g, A, b, lo, hi, rho)

    # do-while: the dual point at y, then a step of the problems still going (NaN data: pg is
    # NaN, the problem stops); the step only while one of the block's problems goes
    def body(c):
        k, y, _ = c
        s = _dual_point(y, *data, box_abs)
        go = (k < max_iter) & (s[-1] > tol)
        more = jnp.max(go.astype(jnp.int32)) > 0  # (any(): Triton's lowering has no reduce_or)

        def step():
            return _line_search(s, _direction(s, rho, eps, tau), *data, t_ref)

        y_new = jax.lax.cond(more, step, lambda: y)
        y = [jnp.where(go, new, old) for new, old in zip(y_new, y, strict=True)]
        return k + go.astype(jnp.int32), y, more

    k0 = jnp.zeros(rho.shape, jnp.int32)
    k, y, _ = jax.lax.while_loop(lambda c: c[2], body, (k0, y0, jnp.bool_(True)))
    for i in range(m):
        y_ref[i, :] = y[i]
    k_ref[0, :] = k


def _finite(x):
    """isfinite as a comparison (NaN and +-inf fail it): Triton lowers comparisons."""
    return jnp.abs(x) < jnp.inf


def _sum(terms):
    """Left to right (the kernel's sums over n and m run in index order)."""
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def _dual_point(y, h, g, A, b, lo, hi, rho, box_abs):
    """`solver._dual_point` on lists: (y, u, r, M, binding, pg) (not the free set nor viol: the
    loop reads neither)."""
    m, n = len(y), len(h)
    u = [(_sum([A[i][j] * y[i] for i in range(m)]) - g[j]) / h[j] for j in range(n)]
    x = [jnp.clip(u[j], lo[j], hi[j]) for j in range(n)]
    free = [(u[j] > lo[j]) & (u[j] < hi[j]) for j in range(n)]
    cancel = [jnp.where(free[j], (_sum([jnp.abs(A[i][j]) * y[i] for i in range(m)])
                                  + jnp.abs(g[j])) / h[j], 0.0) for j in range(n)]  # fmt: skip
    dinv = [jnp.where(free[j], 1.0 / h[j], 0.0) for j in range(n)]
    ax = [_sum([A[i][j] * x[j] for j in range(n)]) for i in range(m)]
    M = [[None] * m for _ in range(m)]  # symmetric: the upper triangle, mirrored
    for i in range(m):
        for k in range(i, m):
            M[i][k] = M[k][i] = _sum([A[i][j] * (A[k][j] * dinv[j]) for j in range(n)])
    mag = [_sum([jnp.abs(A[i][j]) * (box_abs[j] + cancel[j]) for j in range(n)])
           for i in range(m)]  # fmt: skip
    r = [b[i] - ax[i] for i in range(m)]
    scale = [1.0 + jnp.abs(b[i]) + mag[i] for i in range(m)]
    binding = [((y[i] <= 0) & (r[i] <= 0)) | ((y[i] >= rho) & (r[i] >= 0)) for i in range(m)]
    pg = functools.reduce(jnp.maximum, [jnp.abs(jnp.where(binding[i], 0.0, r[i])) / scale[i]
                                        for i in range(m)])  # fmt: skip
    return y, u, r, M, binding, pg


def _direction(s, rho, eps, tau):
    """`solver._newton_direction` on lists."""
    y, _, r, M, binding, _ = s
    m = len(y)

    def blocked(d):
        return [((d[i] < 0) & (y[i] <= 0)) | ((d[i] > 0) & (y[i] >= rho)) for i in range(m)]

    act = [~binding[i] for i in range(m)]
    d = S._gauss_jordan(M, r, act, eps, tau)
    if m > 1:
        d = S._gauss_jordan(M, r, [a & ~bl for a, bl in zip(act, blocked(d), strict=True)], eps,
                            tau)  # fmt: skip
    return [jnp.where(bl, 0.0, di) for bl, di in zip(blocked(d), d, strict=True)]


def _line_search(s, d, h, g, A, b, lo, hi, rho, t_ref):
    """`solver._line_search` on lists: the new multipliers. The derivative psi'(t) at each of
    the 2n + 2 candidate steps in turn, the bracket's four maxima running; the 2n breakpoints
    go through t_ref (2n, block), a loop reading them back one at a time (unrolled, the
    kernel took minutes to compile)."""
    del g
    y, u = s[0], s[1]
    m, n = len(y), len(h)
    v = [_sum([A[i][j] * d[i] for i in range(m)]) for j in range(n)]
    w = [v[j] / h[j] for j in range(n)]
    inf = jnp.inf
    t_lim = []
    for i in range(m):
        d_safe = jnp.where(d[i] != 0, d[i], 1.0)
        t_lim.append(jnp.where(d[i] > 0, (rho - y[i]) / d_safe,
                               jnp.where(d[i] < 0, -y[i] / d_safe, inf)))  # fmt: skip
    t_max = functools.reduce(jnp.minimum, t_lim)
    t_max = jnp.where(_finite(t_max), t_max, 0.0)
    for at, bound in enumerate((lo, hi)):
        for j in range(n):
            w_safe = jnp.where(w[j] != 0, w[j], 1.0)
            t_ref[at * n + j, :] = jnp.where(w[j] != 0, (bound[j] - u[j]) / w_safe, 0.0)
    db = _sum([d[i] * b[i] for i in range(m)])

    def bracket(t, brackets=None):
        t = jnp.clip(t, 0.0, t_max)
        dpsi = db - _sum([jnp.clip(u[j] + w[j] * t, lo[j], hi[j]) * v[j] for j in range(n)])
        pos = dpsi > 0
        values = (jnp.where(pos, t, 0.0), jnp.where(pos, -dpsi, -inf),
                  jnp.where(pos, -inf, -t), jnp.where(pos, -inf, dpsi))  # fmt: skip
        return values if brackets is None else tuple(map(jnp.maximum, brackets, values))

    brackets = bracket(t_max, bracket(jnp.zeros_like(t_max)))
    brackets = jax.lax.fori_loop(0, 2 * n, lambda c, br: bracket(t_ref[c, :], br), brackets)
    t_a, s_a, t_b, s_b = brackets
    s_a, t_b = -s_a, -t_b
    den = s_a - s_b
    ok = _finite(den) & (den > 0)
    t_int = t_a + jnp.where(ok, s_a * (t_b - t_a) / jnp.where(ok, den, 1.0), 0.0)
    t = jnp.where(_finite(s_a), jnp.clip(t_int, t_a, t_b), 0.0)
    t = jnp.where(_finite(t_b), t, t_max)
    return [jnp.where(t >= t_lim[i], jnp.where(d[i] > 0, rho, 0.0),
                      jnp.clip(y[i] + t * d[i], 0.0, rho)) for i in range(m)]  # fmt: skip
