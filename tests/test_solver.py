"""Tests of the solver driver: strong-Wolfe search, L-BFGS on known optima, vmap/jit safety."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from jsmplx._solver import (
    METHODS,
    IterationBudget,
    LBFGSMemory,
    StrongWolfe,
    StrongWolfeLBFGS,
    minimize,
    minimize_stages,
)

C1, C2 = 1e-4, 0.9


def rosenbrock(y: jax.Array, args: object = None) -> jax.Array:
    """Extended Rosenbrock function; minimum 0 at (1, …, 1)."""
    del args
    return jnp.sum(100.0 * (y[1:] - y[:-1] ** 2) ** 2 + (1.0 - y[:-1]) ** 2)


def rosen_start(n: int) -> jax.Array:
    """The classical start (−1.2, 1, −1.2, 1, …)."""
    return jnp.full(n, -1.2).at[1::2].set(1.0)


def _vdot(a: object, b: object) -> jax.Array:
    return sum(jnp.vdot(x, z) for x, z in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


# ---------------------------------------------------------------------------------------------
# The search state machine, driven by hand on 1-D line functions φ(α) (p = +1, y = α).
# Test functions 1-3 of Moré & Thuente (1994), a badly scaled quadratic, and a steep cubic.
# ---------------------------------------------------------------------------------------------


def _mt1(a: jax.Array) -> jax.Array:
    return -a / (a**2 + 2.0)


def _mt2(a: jax.Array) -> jax.Array:
    return (a + 0.004) ** 5 - 2.0 * (a + 0.004) ** 4


def _mt3(a: jax.Array) -> jax.Array:
    beta, ell = 0.01, 39.0
    phi0 = jnp.where(
        a <= 1.0 - beta,
        1.0 - a,
        jnp.where(a >= 1.0 + beta, a - 1.0, (a - 1.0) ** 2 / (2.0 * beta) + beta / 2.0),
    )
    return phi0 + 2.0 * (1.0 - beta) / (ell * math.pi) * jnp.sin(ell * math.pi / 2.0 * a)


def _quad(a: jax.Array) -> jax.Array:
    return 1e6 * (a - 3.0) ** 2


def _cubic(a: jax.Array) -> jax.Array:
    return a**3 - 50.0 * a


LINE_FUNCTIONS = {"mt1": _mt1, "mt2": _mt2, "mt3": _mt3, "quad": _quad, "cubic": _cubic}


def _run_line_search(phi, alpha0: float) -> tuple[float, int, bool]:
    """Drive ``StrongWolfe.step`` from ``y = 0`` until it accepts; return (α, trials, wolfe)."""
    search = StrongWolfe(c1=C1, c2=C2)
    val_grad = jax.value_and_grad(lambda v: phi(v[0]))
    y = jnp.zeros(1)
    f0, g0 = val_grad(y)
    f_info = optx.FunctionInfo.EvalGrad(f0, g0)
    state = search.init(y, f_info)
    state = eqx.tree_at(lambda s: s.alpha, state, jnp.asarray(alpha0))
    for trial in range(1, search.max_trials + 2):
        y_eval = y + state.alpha
        fa, ga = val_grad(y_eval)
        _, accept, _, new_state = search.step(
            jnp.array(False), y, y_eval, f_info, optx.FunctionInfo.EvalGrad(fa, ga), state
        )
        if bool(accept):
            return float(state.alpha), trial, bool(new_state.last_accept_wolfe)
        state = new_state
    raise AssertionError("the search never accepted")


@pytest.mark.parametrize("name", sorted(LINE_FUNCTIONS))
@pytest.mark.parametrize("alpha0", [1e-3, 1e-1, 1.0, 10.0, 1e3])
def test_line_search_accepts_strong_wolfe_points(name: str, alpha0: float) -> None:
    phi = LINE_FUNCTIONS[name]
    dphi = jax.grad(phi)
    alpha, trials, wolfe = _run_line_search(phi, alpha0)
    f0, d0 = phi(jnp.array(0.0)), dphi(jnp.array(0.0))
    fa, da = phi(jnp.array(alpha)), dphi(jnp.array(alpha))
    assert float(d0) < 0
    assert alpha > 0
    assert float(fa) <= float(f0 + C1 * alpha * d0), "sufficient decrease violated"
    assert abs(float(da)) <= C2 * abs(float(d0)), "strong curvature violated"
    assert wolfe
    assert trials < StrongWolfe().max_trials  # found, not given up


def test_line_search_gives_up_on_ascent_direction() -> None:
    """p uphill (φ'(0) > 0): the search re-evaluates α = 0 and accepts it (a stall)."""
    search = StrongWolfe()
    y = jnp.zeros(1)
    f_info = optx.FunctionInfo.EvalGrad(jnp.array(0.0), jnp.array([1.0]))
    state = search.init(y, f_info)
    y_eval = y + 1.0
    eval_info = optx.FunctionInfo.EvalGrad(jnp.array(1.0), jnp.array([1.0]))
    alpha, accept, _, state = search.step(jnp.array(False), y, y_eval, f_info, eval_info, state)
    assert not bool(accept) and float(alpha) == 0.0
    _, accept, _, state = search.step(jnp.array(False), y, y, f_info, f_info, state)
    assert bool(accept) and int(state.num_failed) == 1 and not bool(state.last_accept_wolfe)


class _RecordingSearch(optx.AbstractSearch):
    """Wraps a search and records φ(0), φ(α), g(0)·d, g(α)·d of every accepted trial."""

    inner: StrongWolfe
    sink: list = eqx.field(static=True)

    def init(self, y, f_info_struct):  # noqa: ANN001, ANN201
        return self.inner.init(y, f_info_struct)

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):  # noqa: ANN001, ANN201
        out = self.inner.step(first_step, y, y_eval, f_info, f_eval_info, state)
        d = jax.tree.map(lambda a, b: a - b, y_eval, y)
        jax.debug.callback(
            lambda *xs: self.sink.append([np.asarray(x) for x in xs]),
            out[1] & ~first_step,
            f_info.f,
            f_eval_info.f,
            _vdot(f_info.grad, d),
            _vdot(f_eval_info.grad, d),
        )
        return out


@pytest.mark.parametrize("n", [2, 10])
def test_accepted_steps_satisfy_strong_wolfe_in_full_solve(n: int) -> None:
    """Inside optx.minimise under jit: every accepted step meets both conditions.

    In terms of d = y_eval − y = α p: f(y+d) ≤ f(y) + c1 ∇f(y)·d and |∇f(y+d)·d| ≤ c2 |∇f(y)·d|.
    """
    sink: list = []
    solver = StrongWolfeLBFGS(rtol=1e-12, atol=1e-10, search=_RecordingSearch(StrongWolfe(), sink))
    sol = optx.minimise(rosenbrock, solver, rosen_start(n), max_steps=500, throw=False)
    jax.block_until_ready(sol.value)
    accepted = [r[1:] for r in sink if r[0]]
    assert len(accepted) >= 20
    for f0, fa, g0d, gad in accepted:
        assert g0d < 0
        assert fa <= f0 + C1 * g0d + 1e-14 * abs(f0)
        assert abs(gad) <= C2 * abs(g0d)
    assert int(sol.state.search_state.num_failed) == 0
    np.testing.assert_allclose(sol.value, np.ones(n), atol=1e-5)


# ---------------------------------------------------------------------------------------------
# Known optima
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n, budget", [(2, 60), (10, 120)])
def test_rosenbrock_reaches_optimum(n: int, budget: int) -> None:
    y, st = minimize(rosenbrock, rosen_start(n), max_steps=budget, rtol=1e-14, atol=1e-10)
    assert bool(st.converged)
    assert st.result == optx.RESULTS.successful
    np.testing.assert_allclose(y, np.ones(n), atol=1e-5)
    assert float(st.value) < 1e-10
    _, base = minimize(
        rosenbrock, rosen_start(n), method="optx_lbfgs", max_steps=budget, rtol=1e-14, atol=1e-10
    )
    print(
        f"\nRosenbrock {n}-D, budget {budget}: strong-Wolfe L-BFGS f={float(st.value):.3e} "
        f"({int(st.num_steps)} it, {int(st.num_evals)} evals); optx.LBFGS "
        f"f={float(base.value):.3e} ({int(base.num_steps)} it, {int(base.num_evals)} evals)"
    )
    if n == 2:  # robust: backtracking L-BFGS is still crawling along the valley here
        assert float(st.value) <= float(base.value)


@pytest.mark.parametrize("method", METHODS)
def test_every_method_solves_rosenbrock_10d(method: str) -> None:
    y, st = minimize(
        rosenbrock,
        rosen_start(10),
        method=method,
        max_steps=300,
        max_evals=3000,
        rtol=1e-14,
        atol=1e-9,
    )
    np.testing.assert_allclose(y, np.ones(10), atol=1e-4)


def test_quadratic_bowl() -> None:
    """f = ½ (y − c)ᵀ A (y − c) with cond(A) = 1e2 and a rotated eigenbasis; L-BFGS finds c.

    (At cond 1e4 every L-BFGS here, scipy's included, needs hundreds of iterations.)
    """
    n = 20
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    a = jnp.asarray(q @ np.diag(np.logspace(0, 2, n)) @ q.T)
    c = jnp.asarray(rng.normal(size=n))

    def bowl(y: jax.Array, args: tuple) -> jax.Array:
        a_, c_ = args
        r = y - c_
        return 0.5 * r @ a_ @ r

    y, st = minimize(bowl, jnp.zeros(n), (a, c), max_steps=150, rtol=1e-15, atol=1e-8)
    np.testing.assert_allclose(y, c, atol=1e-7)
    assert bool(st.converged)


def test_pytree_variables_under_jit_with_aux() -> None:
    """y a dict of arrays, fn with aux, called inside jit; float64 throughout."""
    target = {"pose": jnp.arange(6.0).reshape(2, 3), "transl": jnp.array([0.1, -2.0, 40.0])}
    scale = {"pose": jnp.array(1.0), "transl": jnp.array(1e4)}  # badly scaled on purpose

    def loss(y: dict, args: dict) -> tuple[jax.Array, dict]:
        terms = {k: args[k] * jnp.sum((y[k] - target[k]) ** 2) for k in y}
        return terms["pose"] + terms["transl"], terms

    y0 = jax.tree.map(jnp.zeros_like, target)
    y, st = jax.jit(lambda y0, s: minimize(loss, y0, s, max_steps=50))(y0, scale)
    for k in target:
        assert y[k].dtype == jnp.float64
        np.testing.assert_allclose(y[k], target[k], atol=1e-6)
    assert set(st.aux) == {"pose", "transl"}
    np.testing.assert_allclose(st.aux["pose"] + st.aux["transl"], st.value)


@pytest.mark.parametrize("method", METHODS)
def test_stats_values_equal_direct_evaluation(method: str) -> None:
    """``value``/``aux`` are fn at the returned y and ``initial_value`` is fn at y0 (taken
    from the solver state for strong_wolfe_lbfgs, re-evaluated for the others), per row
    under vmap too."""

    def loss(y: jax.Array, args: tuple) -> tuple[jax.Array, dict]:
        f = _scaled_rosen(y, args)
        return f, {"f": f, "y0": y[0]}

    a = jnp.array([1e-2, 1.0, 1e3])
    c = jnp.stack([jnp.full(4, v) for v in (0.5, 1.0, 2.0)])
    y0 = jnp.stack([jnp.zeros(4), jnp.full(4, -1.0), jnp.full(4, 0.3)])
    solve = jax.jit(jax.vmap(lambda y, a_, c_: minimize(loss, y, (a_, c_), method=method,
                                                        max_steps=12)))  # fmt: skip
    yb, sb = solve(y0, a, c)
    for i in range(3):
        f_end, aux_end = loss(yb[i], (a[i], c[i]))
        np.testing.assert_allclose(sb.value[i], f_end, rtol=1e-12)
        np.testing.assert_allclose(sb.aux["f"][i], f_end, rtol=1e-12)
        np.testing.assert_allclose(sb.aux["y0"][i], aux_end["y0"], rtol=1e-12)
        np.testing.assert_allclose(sb.initial_value[i], loss(y0[i], (a[i], c[i]))[0], rtol=1e-12)
        assert float(sb.value[i]) < float(sb.initial_value[i])


@pytest.mark.parametrize("method", METHODS)
def test_float32_variables_under_x64(method: str) -> None:
    """With x64 on (as in this suite) float32 variables are solved (in float64) and come back
    as float32; fn is called with float32 leaves."""
    assert jnp.zeros(()).dtype == jnp.float64
    seen = []

    def loss(y: dict, args: None) -> jax.Array:
        seen.append(y["a"].dtype)
        return jnp.sum((y["a"] - 1.5) ** 2) + jnp.sum((y["b"] + 0.5) ** 2)

    y0 = {"a": jnp.zeros(3, jnp.float32), "b": jnp.zeros((2, 2), jnp.float32)}
    y, st = jax.jit(lambda y0: minimize(loss, y0, method=method, max_steps=40))(y0)
    assert y["a"].dtype == jnp.float32 and y["b"].dtype == jnp.float32
    assert set(seen) == {jnp.dtype(jnp.float32)}
    np.testing.assert_allclose(y["a"], 1.5, atol=1e-4)
    np.testing.assert_allclose(y["b"], -0.5, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# Budget, freezing and vmap
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["strong_wolfe_lbfgs", "optx_lbfgs"])
def test_iteration_budget_is_exact(method: str) -> None:
    _, st = minimize(rosenbrock, rosen_start(10), method=method, max_steps=7, max_evals=1000)
    assert int(st.num_steps) == 7
    assert not bool(st.converged)
    assert st.result == optx.RESULTS.successful


def test_evaluation_cap_reports_max_steps_reached() -> None:
    _, st = minimize(rosenbrock, rosen_start(10), max_steps=100, max_evals=10)
    assert int(st.num_evals) == 10
    assert st.result == optx.RESULTS.nonlinear_max_steps_reached


def test_iteration_budget_wraps_for_optx_minimise() -> None:
    solver = IterationBudget(StrongWolfeLBFGS(), 5)
    sol = optx.minimise(rosenbrock, solver, rosen_start(4), max_steps=100)
    assert int(sol.state.num_accepted_steps) == 6  # y0 counts as the first accept


def _scaled_rosen(y: jax.Array, args: tuple) -> jax.Array:
    """a · Rosenbrock(y − c + 1): optimum at c, value scale a."""
    a, c = args
    return a * rosenbrock(y - c + 1.0)


@pytest.mark.parametrize("method", METHODS)
def test_vmap_equals_per_row_solves(method: str) -> None:
    """vmap over differently scaled problems equals the per-row solves, step counts included.

    Row 4 starts at its optimum: it stops on y0 (zero gradient) and must stay frozen while
    the other rows keep iterating inside the same batched while_loop.
    """
    a = jnp.array([1e-2, 1.0, 1e2, 1e4, 1.0])
    c = jnp.stack([jnp.full(4, v) for v in (0.5, 1.0, 2.0, -1.0, 3.0)])
    y0 = jnp.zeros((5, 4)).at[4].set(c[4])

    def solve(y, a_, c_):  # noqa: ANN001, ANN202
        return minimize(_scaled_rosen, y, (a_, c_), method=method, max_steps=60)

    yb, sb = jax.jit(jax.vmap(solve))(y0, a, c)
    for i in range(5):
        yi, si = solve(y0[i], a[i], c[i])
        np.testing.assert_allclose(yb[i], yi, rtol=1e-10, atol=1e-10)
        assert int(sb.num_steps[i]) == int(si.num_steps)
        assert int(sb.num_evals[i]) == int(si.num_evals)
        assert bool(sb.converged[i]) == bool(si.converged)
    np.testing.assert_array_equal(yb[4], y0[4])  # frozen from the start
    assert int(sb.num_steps[4]) <= 1 < int(jnp.min(sb.num_steps[:4]))


@pytest.mark.parametrize("method", METHODS)
def test_closure_over_scanned_weights_inside_vmap(method: str) -> None:
    """The fit's pattern: one minimize per stage in lax.scan, fn closing over the stage's
    (traced) weight, the whole thing vmapped over frames."""
    weights = jnp.array([1e4, 1e2, 1.0])

    def fit(c: jax.Array) -> tuple[jax.Array, jax.Array]:
        def stage(y, w):  # noqa: ANN001, ANN202
            fn = lambda y_, _: w * jnp.sum((y_ - c) ** 2) + jnp.sum(y_**4)  # noqa: E731
            y, st = minimize(fn, y, None, method=method, max_steps=40)
            return y, st.num_steps

        return jax.lax.scan(stage, jnp.zeros(3), weights)

    cs = jnp.array([[1.0, 2.0, 3.0], [0.5, -0.5, 0.0]])
    yb, nb = jax.jit(jax.vmap(fit))(cs)
    for i in range(2):
        yi, ni = fit(cs[i])
        np.testing.assert_allclose(yb[i], yi, rtol=1e-9, atol=1e-9)
        if method != "optx_bfgs":
            np.testing.assert_array_equal(nb[i], ni)
        else:  # dense batched matmuls round differently (~1e-12), which can move the
            # Cauchy stopping test by one step; the L-BFGS methods are bit-identical here.
            assert np.max(np.abs(np.asarray(nb[i]) - np.asarray(ni))) <= 1


def test_second_call_does_not_retrace() -> None:
    traces = []

    def f(y: jax.Array, args: jax.Array) -> jax.Array:
        traces.append(1)
        return jnp.sum((y - args) ** 2)

    minimize(f, jnp.zeros(3), jnp.ones(3))
    n = len(traces)
    minimize(f, jnp.ones(3), jnp.array([2.0, 3.0, 4.0]))
    assert len(traces) == n


# ---------------------------------------------------------------------------------------------
# Stop rule: relative change over a window, floored at the loss's resolution
# ---------------------------------------------------------------------------------------------


def _value_after(fn, y0, k: int) -> float:
    """f after exactly k L-BFGS iterations (the budget only truncates the same iterates; a
    window longer than the run disables the loss test)."""
    _, st = minimize(fn, y0, max_steps=k, rtol=0.0, atol=-1.0, window=k + 1)
    assert int(st.num_steps) == k
    return float(st.value)


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1.0)


def test_stop_is_the_first_flat_window_at_float32_resolution() -> None:
    """A float32 loss with an rtol below its resolution (1e-12): the solve stops at the first
    iteration k with |f_k − f_{k−w}| ≤ 4 eps₃₂ · max(|f|, 1) (RESOLUTION_ULPS); the oracle is
    the same iterates truncated by the budget (the stop test does not change them)."""
    from jsmplx._solver import RESOLUTION_ULPS

    rtol, window = 1e-12, 2
    tol = RESOLUTION_ULPS * float(jnp.finfo(jnp.float32).eps)

    def fn(y, args=None):
        return 10.0 * rosenbrock(y.astype(jnp.float32)) + 3.0

    y0 = rosen_start(2)
    _, st = minimize(fn, y0, max_steps=500, rtol=rtol, atol=-1.0, window=window)
    k = int(st.num_steps)
    assert bool(st.converged) and window <= k < 500, k
    assert _rel(_value_after(fn, y0, k), _value_after(fn, y0, k - window)) <= tol
    if k - 1 >= window:
        assert _rel(_value_after(fn, y0, k - 1), _value_after(fn, y0, k - 1 - window)) > tol


def test_constant_loss_stops_after_exactly_one_window() -> None:
    for window in (1, 4):
        _, st = minimize(lambda y, a: jnp.sum(0.0 * y) + 5.0, jnp.ones(3), max_steps=50,
                         rtol=1e-9, atol=-1.0, window=window)  # fmt: skip
        assert bool(st.converged) and int(st.num_steps) == window


def test_non_finite_start_reports_nan_not_zero() -> None:
    # optimistix ends a solve whose first evaluation (y0 itself) is non-finite before any
    # state update; the loss must then read as NaN (it read as 0.0, which won a hypothesis
    # search against every finite loss); a finite row beside it in a vmap is unaffected
    fn = lambda y, a: jnp.sum((y - 1.0) ** 2)  # noqa: E731
    y0 = jnp.array([[jnp.nan, 1.0], [3.0, -1.0]])
    solve = lambda y: minimize(fn, y, max_steps=30, rtol=1e-6, window=5)  # noqa: E731
    _, st = jax.vmap(solve)(y0)
    assert np.isnan(st.value[0]) and np.isnan(st.initial_value[0])
    assert st.value[1] < 1e-6 and float(st.initial_value[1]) == 8.0


def test_unit_scale_is_the_unscaled_solve() -> None:
    """``scale`` of ones is a change of variables by 1: the same solve, up to the round-off of
    a differently fused program (float64)."""
    y0 = rosen_start(6)
    y1, s1 = minimize(rosenbrock, y0, max_steps=40)
    y2, s2 = minimize(rosenbrock, y0, max_steps=40, scale=jnp.ones(6))
    np.testing.assert_allclose(y2, y1, rtol=1e-9)
    assert int(s1.num_steps) == int(s2.num_steps)


def test_diagonal_scaling_of_a_badly_scaled_bowl() -> None:
    """f = Σ a_i (y_i − c_i)² with a_i from 1 to 1e8 (the spread of the fit's Hessian
    diagonal). Unscaled, L-BFGS is still far from c after 20 iterations; with the Jacobi
    scales ``1/√a`` the problem is the unit bowl in z and the solve ends at c within a few
    iterations, returned in the original variables (a dict with a float32 leaf)."""
    a = {"t": jnp.array([1e8, 1e7]), "e": jnp.logspace(0, 4, 6).astype(jnp.float32)}
    c = {"t": jnp.array([0.3, -2.0]), "e": jnp.linspace(-1.0, 1.0, 6).astype(jnp.float32)}

    def bowl(y: dict, args: None) -> jax.Array:
        return sum(jnp.sum(a[k] * (y[k] - c[k]) ** 2) for k in y)

    y0 = jax.tree.map(jnp.zeros_like, c)
    y_raw, st_raw = minimize(bowl, y0, max_steps=20, rtol=1e-15, atol=1e-12)
    s = jax.tree.map(lambda x: 1.0 / jnp.sqrt(x), a)
    y, st = minimize(bowl, y0, max_steps=20, rtol=1e-15, atol=1e-12, scale=s)
    assert y["e"].dtype == jnp.float32 and y["t"].dtype == jnp.float64
    for k in c:
        np.testing.assert_allclose(y[k], c[k], atol=1e-6)
    assert int(st.num_steps) <= 5
    raw_gap = max(float(jnp.max(jnp.abs(y_raw[k] - c[k]))) for k in c)
    assert raw_gap > 1e-2, raw_gap  # the unscaled solve is what the scaling is for


@pytest.mark.parametrize("split", [(5, 7), (12, 8), (3, 20)])
def test_memory_continues_a_solve_exactly(split: tuple[int, int]) -> None:
    """A solve of a + b iterations is the same as a solve of a iterations followed by one of b
    that starts from its curvature pairs (``SolveStats.memory``): the second solve's first
    direction is the L-BFGS one and its first trial the unit step. Without the pairs the second
    solve restarts from ``−∇f`` and ends elsewhere. Also with ``H`` not yet full (a < 10) and
    after the ring has wrapped (a = 12). Float64, no stopping test."""
    a, b = split
    y0 = jnp.linspace(-1.2, 1.0, 10)
    kw = dict(rtol=0.0, atol=0.0)
    y_all, s_all = minimize(rosenbrock, y0, max_steps=a + b, **kw)
    y_a, s_a = minimize(rosenbrock, y0, max_steps=a, **kw)
    assert int(s_a.memory.count) == a and s_a.memory.s.shape == (10, 10)
    y_b, s_b = minimize(rosenbrock, y_a, max_steps=b, memory=s_a.memory, **kw)
    np.testing.assert_allclose(y_b, y_all, rtol=1e-12, atol=1e-12)
    assert float(s_b.value) == pytest.approx(float(s_all.value), rel=1e-12)
    y_cold, _ = minimize(rosenbrock, y_a, max_steps=b, **kw)
    assert float(jnp.max(jnp.abs(y_cold - y_all))) > 1e-3


def test_memory_is_kept_in_the_unscaled_variables() -> None:
    """With ``scale`` the pairs are stored for ``y`` (``s·scale``, ``t/scale``) and mapped
    back on entry: a scaled solve continued from its memory equals the longer scaled solve,
    and the stored pairs are differences of the unscaled iterates (the last ``s`` is the last
    step in ``y``)."""
    y0 = jnp.linspace(-1.2, 1.0, 10)
    sc = jnp.linspace(0.5, 2.0, 10)
    kw = dict(rtol=0.0, atol=0.0, scale=sc)
    y_all, _ = minimize(rosenbrock, y0, max_steps=12, **kw)
    y_a, s_a = minimize(rosenbrock, y0, max_steps=6, **kw)
    y_5, _ = minimize(rosenbrock, y0, max_steps=5, **kw)
    np.testing.assert_allclose(s_a.memory.s[5], y_a - y_5, rtol=1e-9, atol=1e-12)
    y_b, _ = minimize(rosenbrock, y_a, max_steps=6, memory=s_a.memory, **kw)
    np.testing.assert_allclose(y_b, y_all, rtol=1e-12, atol=1e-12)


def test_memory_under_vmap_and_bad_memory() -> None:
    """Per-row memories under ``jit(vmap)`` equal the per-row solves; an empty memory
    (count 0, zero pairs) is the identity start; a memory of the wrong size or for another
    method is refused with a message."""
    y0 = jnp.stack([rosen_start(6), jnp.linspace(-1.0, 0.5, 6)])
    mems = []
    for r in range(2):
        mems.append(minimize(rosenbrock, y0[r], max_steps=4 + 3 * r, rtol=0.0)[1].memory)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *mems)
    run = jax.jit(jax.vmap(lambda y, m: minimize(rosenbrock, y, max_steps=6, memory=m)[0]))
    out = run(y0, stacked)
    for r in range(2):
        one = minimize(rosenbrock, y0[r], max_steps=6, memory=mems[r])[0]
        np.testing.assert_allclose(out[r], one, rtol=1e-10)
    empty = LBFGSMemory(count=jnp.array(0), s=jnp.zeros((10, 6)), t=jnp.zeros((10, 6)))
    np.testing.assert_array_equal(minimize(rosenbrock, y0[0], max_steps=9, memory=empty)[0],
                                  minimize(rosenbrock, y0[0], max_steps=9)[0])  # fmt: skip
    with pytest.raises(ValueError, match="pairs of shape"):
        minimize(rosenbrock, y0[0], memory=mems[0], history=5)
    with pytest.raises(ValueError, match="needs method 'strong_wolfe_lbfgs'"):
        minimize(rosenbrock, y0[0], memory=mems[0], method="optx_lbfgs")


def _staged(y: dict, a: jax.Array, w: jax.Array) -> tuple[jax.Array, dict]:
    """A smooth stage objective whose minimiser moves with the stage's weights ``w``."""
    x = y["x"]
    f = w[0] * jnp.sum((x[1:] - x[:-1] ** 2) ** 2) + jnp.sum((1 - x) ** 2) + w[1] * jnp.sum(
        (x - a) ** 2
    )
    return f, {"twice": 2 * f}


@pytest.mark.parametrize("carry", [False, True])
def test_stages_in_one_loop_equal_one_solve_per_stage(carry: bool) -> None:
    """``minimize_stages`` under ``vmap`` against :func:`minimize` once per stage (stage ``k + 1``
    from stage ``k``'s ``y`` and, with ``carry``, its curvature pairs): every row's stages take
    the same accepted steps to the same values, auxiliaries, verdicts and final memory
    (float64, up to round-off), though the rows stop at different iterations."""
    weights = jnp.array([[10.0, 1.0], [50.0, 0.1], [100.0, 0.0]])
    rows = jnp.asarray(np.random.default_rng(0).normal(size=(5, 6)))
    kw = dict(max_steps=40, rtol=1e-6, window=5)
    empty = LBFGSMemory(count=jnp.zeros((5,), jnp.int32), s=jnp.zeros((5, 10, 6)),
                        t=jnp.zeros((5, 10, 6)))  # fmt: skip
    mem0 = empty if carry else None

    def per_stage(y0, a, mem):
        y, out = {"x": y0}, []
        for w in weights:
            y, st = minimize(lambda q, b, w=w: _staged(q, b, w), y, a, memory=mem, **kw)
            mem = st.memory if mem is not None else None
            out.append(st)
        return y, out, mem

    ys, ref, mem_ref = jax.jit(jax.vmap(per_stage))(rows, 0.5 * rows, mem0)
    one_loop = lambda y0, a, mem: minimize_stages(_staged, {"x": y0}, a, weights, memory=mem, **kw)  # noqa: E731
    yp, got, mem_got = jax.jit(jax.vmap(one_loop))(rows, 0.5 * rows, mem0)
    np.testing.assert_allclose(yp["x"], ys["x"], atol=1e-9)
    for k, st in enumerate(ref):
        np.testing.assert_array_equal(got.num_steps[:, k], st.num_steps)
        # a line search's trial count can move by one where a test lands within round-off
        # of its threshold (minimize itself does so between batches of 2 and 5 rows here)
        assert np.abs(np.asarray(got.num_evals[:, k]) - np.asarray(st.num_evals)).max() <= 1
        np.testing.assert_array_equal(got.converged[:, k], st.converged)
        np.testing.assert_array_equal(got.result._value[:, k], st.result._value)
        np.testing.assert_allclose(got.value[:, k], st.value, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got.initial_value[:, k], st.initial_value, rtol=1e-9)
        np.testing.assert_allclose(got.aux["twice"][:, k], st.aux["twice"], rtol=1e-9, atol=1e-12)
    steps = np.stack([np.asarray(st.num_steps) for st in ref], 1)
    assert np.ptp(steps, axis=0).max() >= 5 and np.asarray(got.converged).all()
    with pytest.raises(ValueError, match="at least one stage"):
        minimize_stages(_staged, {"x": rows[0]}, rows[0], weights[:0], memory=None, **kw)
    if not carry:
        assert mem_got is None and mem_ref is None
        return
    np.testing.assert_array_equal(mem_got.count, mem_ref.count)
    # one row at a time (no batch round-off) the final pairs agree to round-off amplified
    # over three stages: measured at most 7.6e-8 of the largest entry on these rows
    for i in range(2):
        m = jax.tree_util.tree_map(lambda x, i=i: x[i], empty)
        _, _, a = jax.jit(one_loop)(rows[i], 0.5 * rows[i], m)
        _, _, b = jax.jit(per_stage)(rows[i], 0.5 * rows[i], m)
        for x, y in ((a.s, b.s), (a.t, b.t)):
            np.testing.assert_allclose(x, y, atol=2e-7 * float(jnp.abs(y).max()))
