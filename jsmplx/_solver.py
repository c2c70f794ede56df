"""The solver driver: L-BFGS with a strong-Wolfe line search, one call per annealing stage.

SMPLify-X minimises each stage's objective with L-BFGS and a strong-Wolfe line search
(Nocedal & Wright, *Numerical Optimization*, 2nd ed., Alg. 3.5 bracketing + Alg. 3.6 zoom, and
Alg. 7.4/7.5 for L-BFGS). optimistix 0.1.0 ships L-BFGS with a backtracking Armijo search only,
and its quasi-Newton step hands a search just the loss at a trial point. This module adds

- :class:`StrongWolfe`, an ``optx.AbstractSearch`` that runs Alg. 3.5/3.6 as a state machine,
  one trial point per optimistix iteration;
- :class:`StrongWolfeLBFGS`, an ``optx.AbstractLBFGS`` whose step evaluates value *and*
  gradient at every trial point and hands ``FunctionInfo.EvalGrad`` to its search, so the
  curvature condition can be tested;
- :class:`IterationBudget`, a wrapper that stops any optimistix quasi-Newton solver after a fixed
  number of accepted steps (L-BFGS iterations);
- :func:`minimize`, the driver the fitting code calls once per stage;
- :func:`minimize_stages`, consecutive stages in one loop, each row moving on to its next
  stage as soon as it stops (no waiting for the other rows of a ``vmap``).

Budget and convergence. ``max_steps`` counts *accepted* quasi-Newton steps (L-BFGS iterations,
the ``max_iter`` of ``torch.optim.LBFGS`` that the reference uses); ``max_evals`` caps the number
of function(-and-gradient) evaluations, line-search trials included. A row stops when its
relative loss change ``|f_k − f_{k−1}| / max(|f_{k−1}|, |f_k|, 1) ≤ rtol`` or its gradient
max-norm ``≤ atol``, or when its budget is spent. optimistix iterates in ``lax.while_loop``;
under ``jax.vmap`` the loop keeps running while *any* row is active and the batching rule of
``while_loop`` selects the old carry for rows whose predicate is already false, so a finished row
is frozen and ``vmap(minimize)`` equals the per-row solves.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, TypeAlias

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int, PyTree, Scalar

__all__ = [
    "StrongWolfe",
    "StrongWolfeLBFGS",
    "IterationBudget",
    "SolveStats",
    "LBFGSMemory",
    "Method",
    "METHODS",
    "DEFAULT_METHOD",
    "RESOLUTION_ULPS",
    "minimize",
    "minimize_stages",
]

Method: TypeAlias = Literal["strong_wolfe_lbfgs", "optx_lbfgs", "jaxopt_lbfgs_zoom", "optx_bfgs"]
METHODS: tuple[Method, ...] = (
    "strong_wolfe_lbfgs",
    "optx_lbfgs",
    "jaxopt_lbfgs_zoom",
    "optx_bfgs",
)
# Chosen by benchmarks/solvers.py (see benchmarks/RESULTS.md, "## Solvers").
DEFAULT_METHOD: Method = "strong_wolfe_lbfgs"

_BRACKET, _ZOOM, _FORCE = 0, 1, 2

#: The relative-change test of :class:`StrongWolfeLBFGS` never uses a tolerance below this many
#: machine epsilons of the loss's dtype (float32: 4.8e-7; float64: 8.9e-16).
RESOLUTION_ULPS = 4.0


# --------------------------------------------------------------------------------------------
# Small pytree helpers
# --------------------------------------------------------------------------------------------


def _tree_dot(a: PyTree[Array], b: PyTree[Array]) -> Scalar:
    """Euclidean inner product of two pytrees of the same structure."""
    leaves = [jnp.vdot(x, z) for x, z in zip(jtu.tree_leaves(a), jtu.tree_leaves(b), strict=True)]
    return sum(leaves, jnp.zeros((), dtype=jnp.result_type(*leaves)))


def _tree_sub(a: PyTree[Array], b: PyTree[Array]) -> PyTree[Array]:
    return jtu.tree_map(lambda x, z: x - z, a, b)


def _tree_l1(a: PyTree[Array]) -> Scalar:
    return sum(jnp.sum(jnp.abs(x)) for x in jtu.tree_leaves(a))


def _filter_cond(pred: Bool[Array, ""], true_fun: Callable, false_fun: Callable, *operands: Any):
    """``lax.cond`` over pytrees that hold non-array leaves (closure-converted operators).

    Both branches must return the same static (non-array) part; only arrays cross the cond.
    """
    dynamic, static = eqx.partition(operands, eqx.is_array)

    def wrap(fun: Callable) -> Callable:
        def branch(dyn: Any) -> Any:
            out = fun(*eqx.combine(dyn, static))
            dyn_out, static_out = eqx.partition(out, eqx.is_array)
            return dyn_out, eqx.internal.Static(static_out)

        return branch

    dyn_out, static_out = jax.lax.cond(pred, wrap(true_fun), wrap(false_fun), dynamic)
    return eqx.combine(dyn_out, static_out.value)


# --------------------------------------------------------------------------------------------
# Strong-Wolfe line search (Nocedal & Wright Alg. 3.5 + 3.6) as an optimistix search
# --------------------------------------------------------------------------------------------


def _cubic_minimiser(
    a: Scalar, fa: Scalar, da: Scalar, b: Scalar, fb: Scalar, db: Scalar
) -> tuple[Scalar, Bool[Array, ""]]:
    """Minimiser of the cubic interpolating ``φ, φ'`` at ``a`` and ``b`` (N&W Eq. 3.59).

    Returns ``(x, ok)``; ``ok`` is False where the cubic has no finite minimiser (then ``x`` is
    a harmless placeholder). All divisions are on safe denominators, so no NaN is produced.
    """
    same = a == b
    ab = jnp.where(same, 1.0, a - b)
    d1 = da + db - 3.0 * (fa - fb) / ab
    disc = d1 * d1 - da * db
    ok = (~same) & (disc >= 0) & jnp.isfinite(d1) & jnp.isfinite(disc)
    d2 = jnp.sign(b - a) * jnp.sqrt(jnp.where(ok, disc, 0.0))
    denom = db - da + 2.0 * d2
    ok = ok & (denom != 0)
    x = b - (b - a) * (db + d2 - d1) / jnp.where(ok, denom, 1.0)
    ok = ok & jnp.isfinite(x)
    return jnp.where(ok, x, 0.5 * (a + b)), ok


class _StrongWolfeState(eqx.Module):
    """State of one line search, carried across optimistix iterations.

    ``alpha`` is the step of the trial point being evaluated (``y_eval = y + alpha p``);
    ``trial`` its 1-based index within the current search; ``stage`` is bracketing (Alg. 3.5),
    zoom (Alg. 3.6) or a forced re-evaluation of the best point after the search gave up.
    ``warm``: the solve started from stored curvature pairs, so its first direction is a
    quasi-Newton one and its first search starts from ``step_init`` too.
    """

    alpha: Float[Array, ""]
    stage: Int[Array, ""]
    trial: Int[Array, ""]
    num_searches: Int[Array, ""]
    dphi0: Float[Array, ""]
    alpha_prev: Float[Array, ""]
    f_prev: Float[Array, ""]
    df_prev: Float[Array, ""]
    alpha_lo: Float[Array, ""]
    f_lo: Float[Array, ""]
    df_lo: Float[Array, ""]
    alpha_hi: Float[Array, ""]
    f_hi: Float[Array, ""]
    df_hi: Float[Array, ""]
    last_accept_wolfe: Bool[Array, ""]
    num_failed: Int[Array, ""]
    warm: Bool[Array, ""]


class StrongWolfe(optx.AbstractSearch):
    """Strong-Wolfe line search: bracketing (N&W Alg. 3.5) then zoom (N&W Alg. 3.6).

    optimistix calls a search once per trial point, so each call to :meth:`step` performs one
    iteration of Alg. 3.5 or Alg. 3.6 on the point just evaluated and returns the next trial
    step. An accepted step satisfies

    - sufficient decrease (Armijo, N&W Eq. 3.7a): ``φ(α) ≤ φ(0) + c1 α φ'(0)``,
    - strong curvature (N&W Eq. 3.7b): ``|φ'(α)| ≤ c2 |φ'(0)|``,

    with ``φ(α) = f(y + α p)``. It needs ``FunctionInfo.EvalGrad`` (or richer) at the trial
    point, which :class:`StrongWolfeLBFGS` provides; optimistix's own quasi-Newton solvers
    pass only ``Eval`` and are rejected.

    The first search of a solve starts from ``α = step_init · min(1, 1/‖g‖₁)`` (the
    ``torch.optim.LBFGS`` choice: the first direction is ``−g`` and may be badly scaled),
    later ones, and the first one of a solve started from stored curvature pairs, from
    ``α = step_init`` (the unit quasi-Newton step, N&W §7.2). Trial steps come
    from safeguarded cubic interpolation (N&W Eq. 3.59); extrapolation during bracketing is
    clipped to ``[α + 1.1 (α − α_prev), α + 10 (α − α_prev)]`` and ``alpha_max``, interpolation
    during zoom to the inner 80 % of the bracket, with bisection where the cubic has no
    minimiser.

    If no strong-Wolfe point is found within ``max_trials`` trials (or the bracket collapses,
    or ``p`` is not a descent direction), the search accepts the trial with the lowest loss
    that satisfied sufficient decrease, or ``α = 0`` (the current point) when none did; the
    solver then sees a zero loss change and stops. Such accepts are counted in
    ``num_failed`` of the state.
    """

    c1: float = 1e-4
    c2: float = 0.9
    step_init: float = 1.0
    max_trials: int = eqx.field(default=20, static=True)
    alpha_max: float = 1e10

    def init(self, y: PyTree[Array], f_info_struct: optx.FunctionInfo) -> _StrongWolfeState:
        """Empty state; the first call (``first_step=True``) starts the first search."""
        del f_info_struct
        dtype = jnp.result_type(*jtu.tree_leaves(y))
        z = jnp.zeros((), dtype)
        i0 = jnp.array(0)
        return _StrongWolfeState(
            alpha=z + self.step_init,
            stage=i0 + _BRACKET,
            trial=i0 + 1,
            num_searches=i0,
            dphi0=z,
            alpha_prev=z,
            f_prev=z,
            df_prev=z,
            alpha_lo=z,
            f_lo=z,
            df_lo=z,
            alpha_hi=z,
            f_hi=z,
            df_hi=z,
            last_accept_wolfe=jnp.array(False),
            num_failed=i0,
            warm=jnp.array(False),
        )

    def step(
        self,
        first_step: Bool[Array, ""],
        y: PyTree[Array],
        y_eval: PyTree[Array],
        f_info: Any,
        f_eval_info: Any,
        state: _StrongWolfeState,
    ) -> tuple[Scalar, Bool[Array, ""], optx.RESULTS, _StrongWolfeState]:
        """One iteration of Alg. 3.5 (stage bracket) or Alg. 3.6 (stage zoom).

        Returns ``(next_step_size, accept, result, state)``; when ``accept`` is True the
        trial point becomes the new iterate and ``next_step_size`` is the first trial of the
        next search.
        """
        if not hasattr(f_eval_info, "grad"):
            raise ValueError(
                "StrongWolfe needs the gradient at the trial point (FunctionInfo.EvalGrad); "
                "use it with StrongWolfeLBFGS, not with optimistix's own quasi-Newton solvers."
            )
        dtype = state.alpha.dtype
        alpha = state.alpha
        safe_alpha = jnp.where(alpha > 0, alpha, 1.0)
        diff = _tree_sub(y_eval, y)  # = alpha p, since the Newton descent is linear in alpha
        phi0 = jnp.asarray(f_info.f, dtype)
        first_trial = state.trial == 1
        # φ'(0) = g(y)·p, fixed for the whole search (computed on its first trial).
        dphi0 = jnp.where(first_trial, _tree_dot(f_info.grad, diff) / safe_alpha, state.dphi0)
        phia = jnp.asarray(f_eval_info.f, dtype)
        dphia = _tree_dot(f_eval_info.grad, diff) / safe_alpha

        # The two strong-Wolfe conditions (N&W Eq. 3.7); NaN/inf at the trial fails both.
        armijo = phia <= phi0 + self.c1 * alpha * dphi0
        curvature = jnp.abs(dphia) <= self.c2 * jnp.abs(dphi0)
        wolfe = armijo & curvature
        descent_ok = dphi0 < 0

        bracket = state.stage == _BRACKET
        zoom = state.stage == _ZOOM
        forced = state.stage == _FORCE

        # --- Alg. 3.5 (bracketing), iteration i with α_i = alpha, α_{i-1} = prev -------------
        a_prev = jnp.where(first_trial, 0.0, state.alpha_prev)
        f_prev = jnp.where(first_trial, phi0, state.f_prev)
        df_prev = jnp.where(first_trial, dphi0, state.df_prev)
        # step 5: φ(α_i) > φ(0) + c1 α_i φ'(0), or φ(α_i) ≥ φ(α_{i-1})  →  zoom(α_{i-1}, α_i)
        b_zoom_hi = ~armijo | ~(phia < f_prev)
        # step 7: |φ'(α_i)| ≤ −c2 φ'(0)  →  accept α_i
        b_accept = ~b_zoom_hi & curvature
        # step 8: φ'(α_i) ≥ 0  →  zoom(α_i, α_{i-1})
        b_zoom_lo = ~b_zoom_hi & ~curvature & (dphia >= 0)
        # step 9: otherwise choose α_{i+1} ∈ (α_i, α_max)
        b_extrap = ~b_zoom_hi & ~curvature & ~(dphia >= 0)
        width = alpha - a_prev
        x, ok = _cubic_minimiser(a_prev, f_prev, df_prev, alpha, phia, dphia)
        # The bracket width grows by ≥ 2.1× per trial (no collapse), at most 11×.
        lower, upper = alpha + 1.1 * width, alpha + 10.0 * width
        a_extrap = jnp.minimum(jnp.clip(jnp.where(ok, x, upper), lower, upper), self.alpha_max)
        b_at_max = b_extrap & (alpha >= self.alpha_max)

        # --- Alg. 3.6 (zoom), trial α_j between α_lo and α_hi ---------------------------------
        # step: φ(α_j) > φ(0) + c1 α_j φ'(0), or φ(α_j) ≥ φ(α_lo)  →  α_hi ← α_j
        z_hi = ~armijo | ~(phia < state.f_lo)
        # step: |φ'(α_j)| ≤ −c2 φ'(0)  →  accept α_j
        z_accept = ~z_hi & curvature
        # step: φ'(α_j)(α_hi − α_lo) ≥ 0  →  α_hi ← α_lo;  then α_lo ← α_j
        z_swap = ~z_hi & ~curvature & (dphia * (state.alpha_hi - state.alpha_lo) >= 0)
        z_lo = ~z_hi & ~curvature

        cur = (alpha, phia, dphia)
        lo_z = (state.alpha_lo, state.f_lo, state.df_lo)
        hi_z = (state.alpha_hi, state.f_hi, state.df_hi)
        prev = (a_prev, f_prev, df_prev)

        def pick(*pairs: tuple[Bool[Array, ""], tuple]) -> tuple:
            out = pairs[-1][1]
            for cond, val in reversed(pairs[:-1]):
                out = tuple(jnp.where(cond, v, o) for v, o in zip(val, out, strict=True))
            return out

        new_lo = pick(
            (bracket & b_zoom_hi, prev),
            (bracket & b_zoom_lo, cur),
            (zoom & z_lo, cur),
            (True, lo_z),
        )
        new_hi = pick(
            (bracket & b_zoom_hi, cur),
            (bracket & b_zoom_lo, prev),
            (zoom & z_hi, cur),
            (zoom & z_swap, lo_z),
            (True, hi_z),
        )
        to_zoom = (bracket & (b_zoom_hi | b_zoom_lo)) | (zoom & ~z_accept)
        lo_a, hi_a = new_lo[0], new_hi[0]
        left, right = jnp.minimum(lo_a, hi_a), jnp.maximum(lo_a, hi_a)
        zw = right - left
        xz, okz = _cubic_minimiser(*new_lo, *new_hi)
        # Safeguard: keep the cubic step 10 % of the bracket away from either end (so the
        # bracket shrinks by ≥ 10 % per trial even when the minimiser sits at an end).
        a_zoom = jnp.clip(xz, left + 0.1 * zw, right - 0.1 * zw)
        a_zoom = jnp.where(okz, a_zoom, 0.5 * (lo_a + hi_a))

        # --- Acceptance and safeguards -------------------------------------------------------
        normal_accept = (bracket & (b_accept | b_at_max)) | (zoom & z_accept)
        wolfe_accept = normal_accept & wolfe
        cur_is_lo = (bracket & b_extrap) | (bracket & b_zoom_lo) | (zoom & z_lo)
        collapsed = to_zoom & (zw <= 1e-12 * jnp.maximum(right, jnp.finfo(dtype).tiny))
        give_up = ~normal_accept & ((state.trial >= self.max_trials) | collapsed | ~descent_ok)
        best_alpha = jnp.where(descent_ok, new_lo[0], 0.0)
        # Give up: accept the trial in hand if it is the best sufficient-decrease point;
        # otherwise re-evaluate the best one (stage "force") and accept that next call.
        accept_now = give_up & cur_is_lo & descent_ok
        force_next = give_up & ~accept_now
        accept = first_step | forced | normal_accept | accept_now

        next_search_alpha = jnp.where(
            first_step & ~state.warm,
            self.step_init * jnp.minimum(1.0, 1.0 / jnp.maximum(_tree_l1(f_eval_info.grad), 1.0)),
            jnp.asarray(self.step_init, dtype),
        )
        cont_alpha = jnp.where(to_zoom, a_zoom, a_extrap)
        next_alpha = jnp.where(force_next, best_alpha, cont_alpha)
        next_alpha = jnp.where(accept, next_search_alpha, next_alpha)
        next_alpha = jnp.asarray(next_alpha, dtype)
        next_stage = jnp.where(
            accept, _BRACKET, jnp.where(force_next, _FORCE, jnp.where(to_zoom, _ZOOM, _BRACKET))
        )
        new_state = _StrongWolfeState(
            alpha=next_alpha,
            stage=next_stage,
            trial=jnp.where(accept, 1, state.trial + 1),
            num_searches=state.num_searches + jnp.where(accept & ~first_step, 1, 0),
            dphi0=dphi0,
            alpha_prev=alpha,
            f_prev=phia,
            df_prev=dphia,
            alpha_lo=new_lo[0],
            f_lo=new_lo[1],
            df_lo=new_lo[2],
            alpha_hi=new_hi[0],
            f_hi=new_hi[1],
            df_hi=new_hi[2],
            last_accept_wolfe=jnp.where(accept, wolfe_accept, state.last_accept_wolfe),
            num_failed=state.num_failed + jnp.where(accept & ~first_step & ~wolfe_accept, 1, 0),
            warm=state.warm,
        )
        return next_alpha, accept, optx.RESULTS.successful, new_state


# --------------------------------------------------------------------------------------------
# L-BFGS whose step gives the search value and gradient at the trial point
# --------------------------------------------------------------------------------------------


class _SWLBFGSState(eqx.Module):
    """Solver state; field names follow optimistix's quasi-Newton state."""

    first_step: Bool[Array, ""]
    y_eval: PyTree[Array]
    search_state: Any
    f_info: Any
    aux: Any
    descent_state: Any
    terminate: Bool[Array, ""]
    result: optx.RESULTS
    num_accepted_steps: Int[Array, ""]
    hessian_update_state: Any
    f_start: Any = None  # f(y0), set by the first step
    f_window: Any = None  # f of the last ``window`` accepted iterates (ring buffer, +inf unset)


class StrongWolfeLBFGS(optx.AbstractLBFGS):
    """L-BFGS (N&W Alg. 7.5; two-loop recursion, N&W Alg. 7.4 / Byrd et al. 1994 Alg. 4.1)
    with a strong-Wolfe line search, drivable by ``optx.minimise``.

    Unlike ``optx.LBFGS``, each step evaluates ``value_and_grad`` at the trial point and passes
    ``FunctionInfo.EvalGrad`` to the search, which the curvature condition needs (the gradient
    is then reused for the L-BFGS update, so an accepted point costs no extra pass).

    Termination, checked on every accepted step (and on ``y0`` for the gradient test):
    ``|f_k − f_{k−w}| ≤ tol · max(|f_{k−w}|, |f_k|, 1)`` (relative loss change over the last
    ``w = window`` iterations, as in the reference's ``ftol``; ``w = 1`` compares consecutive
    iterates) or ``norm(∇f) ≤ atol`` (``norm`` defaults to the max-norm, the reference's
    ``gtol``). ``tol = max(rtol, RESOLUTION_ULPS · eps)`` with ``eps`` the machine epsilon of
    the loss's dtype: a relative change below a few units of the loss's last place is round-off,
    so the test never asks for one (in float32 an ``rtol`` of 1e-9 would only stop on a loss
    that is bit-for-bit unchanged, which round-off decides). ``optx.minimise(max_steps=...)``
    counts function evaluations; wrap in :class:`IterationBudget` to count L-BFGS iterations
    instead.
    """

    rtol: float
    atol: float
    norm: Callable[[PyTree], Scalar]
    use_inverse: bool
    descent: optx.NewtonDescent
    search: optx.AbstractSearch
    history_length: int = eqx.field(static=True)
    verbose: Callable[..., None]
    window: int = eqx.field(static=True, default=1)

    def __init__(
        self,
        rtol: float = 1e-9,
        atol: float = 1e-9,
        norm: Callable[[PyTree], Scalar] = optx.max_norm,
        history_length: int = 10,
        search: optx.AbstractSearch | None = None,
        window: int = 1,
    ):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window = window
        self.rtol = rtol
        self.atol = atol
        self.norm = norm
        self.use_inverse = True
        self.descent = optx.NewtonDescent()
        self.search = StrongWolfe() if search is None else search
        self.history_length = history_length
        self.verbose = _silent

    def init(
        self,
        fn: Callable,
        y: PyTree[Array],
        args: PyTree,
        options: dict[str, Any],
        f_struct: jax.ShapeDtypeStruct,
        aux_struct: PyTree[jax.ShapeDtypeStruct],
        tags: frozenset[object],
    ) -> _SWLBFGSState:
        """Zero history and identity inverse Hessian, or, with ``options["memory"]`` (an
        :class:`LBFGSMemory` in the solver's variables), the inverse-Hessian approximation of
        those curvature pairs; the first step evaluates ``y0``."""
        f = jnp.zeros(f_struct.shape, f_struct.dtype)
        grad = jtu.tree_map(jnp.zeros_like, y)
        f_info, hessian_update_state = self.init_hessian(y, f, grad)
        memory = options.get("memory") if options else None
        search_state = self.search.init(y, eqx.filter_eval_shape(lambda: f_info))
        if memory is not None:
            f_info, hessian_update_state = self._replay(y, f, grad, hessian_update_state,
                                                        memory)  # fmt: skip
            if isinstance(search_state, _StrongWolfeState):
                search_state = eqx.tree_at(lambda t: t.warm, search_state, memory.count > 0)
        f_info_struct = eqx.filter_eval_shape(lambda: f_info)
        return _SWLBFGSState(
            first_step=jnp.array(True),
            y_eval=y,
            search_state=search_state,
            f_info=f_info,
            aux=jtu.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), aux_struct),
            descent_state=self.descent.init(y, f_info_struct),
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
            num_accepted_steps=jnp.array(0),
            hessian_update_state=hessian_update_state,
            f_start=f,
            f_window=jnp.full((self.window,), jnp.inf, f_struct.dtype),
        )

    def _replay(self, y: Array, f: Scalar, grad: Array, update_state: Any,
                memory: LBFGSMemory) -> tuple[Any, Any]:  # fmt: skip
        """The L-BFGS state of stored pairs ``(s_i, t_i)``: optimistix's inverse-Hessian
        ring buffers (Byrd, Nocedal & Schnabel 1994, Alg. 4.1, the two-loop recursion of N&W
        Alg. 7.4) set to the pairs, with ``ρ_i = 1/(s_iᵀt_i)`` (0 in empty slots, which then
        contribute nothing), and the operator built the way optimistix's update builds it (the
        same traced function, so the loop carry keeps its structure). optimistix 0.1.0 (pinned)
        has no public constructor for it; its state fields and operator function are used."""
        from optimistix._solver.limited_memory_bfgs import _lbfgs_inverse_hessian_operator_fn

        st, t = memory.s.astype(y.dtype), memory.t.astype(y.dtype)
        inner = jnp.sum(st * t, axis=1)
        ok = inner > jnp.finfo(inner.dtype).eps
        rho = jnp.where(ok, 1.0 / jnp.where(ok, inner, 1.0), 0.0)
        state = eqx.tree_at(
            lambda q: (q.index_start, q.y_diff_history, q.grad_diff_history, q.inner_history),
            update_state,
            (jnp.asarray(memory.count, update_state.index_start.dtype), st, t,
             rho.astype(update_state.inner_history.dtype)),
        )  # fmt: skip
        operator = lx.FunctionLinearOperator(
            lambda v: _lbfgs_inverse_hessian_operator_fn(v, state),
            jax.eval_shape(lambda: y),
            tags=lx.positive_semidefinite_tag,
        )
        return optx.FunctionInfo.EvalGradHessianInv(f, grad, operator), state

    def step(
        self,
        fn: Callable,
        y: PyTree[Array],
        args: PyTree,
        options: dict[str, Any],
        state: _SWLBFGSState,
        tags: frozenset[object],
    ) -> tuple[PyTree[Array], _SWLBFGSState, Any]:
        """Evaluate the trial point, run one search iteration, update L-BFGS on acceptance.

        1. ``f, ∇f`` at the trial point ``y_eval`` (one forward + one backward pass).
        2. Search step (Alg. 3.5/3.6) on ``EvalGrad(f, ∇f)``: next step size, accept or not.
        3. On acceptance: L-BFGS history update with ``s = y_eval − y``, ``t = ∇f − ∇f_prev``
           (skipped unless ``sᵀt > eps``, which keeps ``H`` positive definite), new direction
           ``p = −H ∇f`` (two-loop recursion), termination test.
        4. Next trial point ``y + α p``.
        """
        (f_eval, aux_eval), grad_eval = jax.value_and_grad(lambda _y: fn(_y, args), has_aux=True)(
            state.y_eval
        )
        eval_info = optx.FunctionInfo.EvalGrad(f_eval, grad_eval)
        step_size, accept, search_result, search_state = self.search.step(
            state.first_step, y, state.y_eval, state.f_info, eval_info, state.search_state
        )

        def accepted(descent_state: Any) -> tuple:
            f_eval_info, hessian_update_state = self.update_hessian(
                y, state.y_eval, state.f_info, eval_info, state.hessian_update_state
            )
            descent_state = self.descent.query(state.y_eval, f_eval_info, descent_state)
            slot = state.num_accepted_steps % self.window
            f_old = state.f_window[slot]  # f of the iterate ``window`` accepts ago (or +inf)
            seen = jnp.isfinite(f_old)
            f_old = jnp.where(seen, f_old, f_eval)
            scale = jnp.maximum(jnp.maximum(jnp.abs(f_old), jnp.abs(f_eval)), 1.0)
            tol = jnp.maximum(self.rtol, RESOLUTION_ULPS * jnp.finfo(f_eval.dtype).eps)
            f_small = seen & (jnp.abs(f_eval - f_old) <= tol * scale)
            g_small = self.norm(grad_eval) <= self.atol
            terminate = jnp.where(state.first_step, g_small, f_small | g_small)
            f_window = state.f_window.at[slot].set(f_eval)
            return (
                state.y_eval,
                f_eval_info,
                aux_eval,
                descent_state,
                terminate,
                hessian_update_state,
                f_window,
            )

        def rejected(descent_state: Any) -> tuple:
            return (
                y,
                state.f_info,
                state.aux,
                descent_state,
                jnp.array(False),
                state.hessian_update_state,
                state.f_window,
            )

        y, f_info, aux, descent_state, terminate, hessian_update_state, f_window = _filter_cond(
            accept, accepted, rejected, state.descent_state
        )
        y_descent, descent_result = self.descent.step(step_size, descent_state)
        y_eval = jtu.tree_map(lambda a, b: a + b, y, y_descent)
        result = optx.RESULTS.where(
            search_result == optx.RESULTS.successful, descent_result, search_result
        )
        new_state = _SWLBFGSState(
            first_step=jnp.array(False),
            y_eval=y_eval,
            search_state=search_state,
            f_info=f_info,
            aux=aux,
            descent_state=descent_state,
            terminate=terminate,
            result=result,
            num_accepted_steps=state.num_accepted_steps + jnp.where(accept, 1, 0),
            hessian_update_state=hessian_update_state,
            f_start=jnp.where(state.first_step, f_eval, state.f_start),
            f_window=f_window,
        )
        return y, new_state, aux

    def terminate(
        self,
        fn: Callable,
        y: PyTree[Array],
        args: PyTree,
        options: dict[str, Any],
        state: _SWLBFGSState,
        tags: frozenset[object],
    ) -> tuple[Bool[Array, ""], optx.RESULTS]:
        """Stop on the tolerance test of the last accepted step."""
        return state.terminate, state.result

    def postprocess(
        self,
        fn: Callable,
        y: PyTree[Array],
        aux: Any,
        args: PyTree,
        options: dict[str, Any],
        state: _SWLBFGSState,
        tags: frozenset[object],
        result: optx.RESULTS,
    ) -> tuple[PyTree[Array], Any, dict[str, Any]]:
        """Nothing to do: ``y`` is the last accepted iterate."""
        return y, aux, {}


class IterationBudget(optx.AbstractMinimiser):
    """Stop a quasi-Newton solver after ``max_steps`` accepted steps (L-BFGS iterations).

    ``optx.minimise(max_steps=...)`` counts solver steps, i.e. function evaluations including
    rejected line-search trials. This wrapper adds the iteration budget of the reference
    (``torch.optim.LBFGS(max_iter=...)``): it terminates once the wrapped solver's
    ``state.num_accepted_steps`` (which counts the evaluation of ``y0`` as the first accept)
    exceeds ``max_steps``. Works with ``StrongWolfeLBFGS`` and optimistix's ``LBFGS``/``BFGS``.
    Reaching the budget is a successful termination; the inner solver's own verdict stays in
    ``state.terminate``.
    """

    solver: optx.AbstractMinimiser
    max_steps: int = eqx.field(static=True)
    rtol: float
    atol: float
    norm: Callable[[PyTree], Scalar]

    def __init__(self, solver: optx.AbstractMinimiser, max_steps: int):
        self.solver = solver
        self.max_steps = max_steps
        self.rtol = solver.rtol
        self.atol = solver.atol
        self.norm = solver.norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):  # noqa: ANN001, ANN201
        """Delegates to the wrapped solver."""
        return self.solver.init(fn, y, args, options, f_struct, aux_struct, tags)

    def step(self, fn, y, args, options, state, tags):  # noqa: ANN001, ANN201
        """Delegates to the wrapped solver."""
        return self.solver.step(fn, y, args, options, state, tags)

    def terminate(self, fn, y, args, options, state, tags):  # noqa: ANN001, ANN201
        """Inner termination, or the iteration budget is spent."""
        done, result = self.solver.terminate(fn, y, args, options, state, tags)
        return done | (state.num_accepted_steps > self.max_steps), result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):  # noqa: ANN001, ANN201
        """Delegates to the wrapped solver."""
        return self.solver.postprocess(fn, y, aux, args, options, state, tags, result)


# --------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------


class LBFGSMemory(eqx.Module):
    """The curvature pairs of an L-BFGS solve (N&W §7.2): ``s_i = y_{i+1} − y_i`` and
    ``t_i = ∇f(y_{i+1}) − ∇f(y_i)`` of its last ``H`` accepted steps, in the flat variables of
    :func:`minimize` (the leaves of ``y`` concatenated, unscaled). Ring buffers: slot
    ``i % H`` holds the pair of update ``i``; ``count`` (int32) updates were made (slots of updates
    not made are zero). :func:`minimize` returns one (``SolveStats.memory``) and can start
    from one (``memory=``): the next solve's first direction is then ``−H∇f`` with ``H`` the
    inverse-Hessian approximation of these pairs instead of the identity."""

    count: Int[Array, ""]
    s: Float[Array, "H n"]
    t: Float[Array, "H n"]


class SolveStats(eqx.Module):
    """Per-solve statistics returned by :func:`minimize` (batched along with ``y``).

    - ``value``: ``f(y)`` at the returned ``y``.
    - ``initial_value``: ``f(y0)``.
    - ``aux``: the auxiliary output of ``fn`` at ``y`` (``None`` if ``fn`` has none).
    - ``num_steps``: accepted quasi-Newton steps (L-BFGS iterations).
    - ``num_evals``: function(-and-gradient) evaluations, line-search trials included.
    - ``converged``: stopped by the tolerance test, not by the budget.
    - ``result``: ``optx.RESULTS`` (``successful`` also when the iteration budget was spent;
      ``nonlinear_max_steps_reached`` when ``max_evals`` ran out first; ``nonfinite``).
    - ``memory``: the final :class:`LBFGSMemory` (``strong_wolfe_lbfgs`` only, else None).
    """

    value: Float[Array, ""]
    initial_value: Float[Array, ""]
    aux: Any
    num_steps: Int[Array, ""]
    num_evals: Int[Array, ""]
    converged: Bool[Array, ""]
    result: optx.RESULTS
    memory: LBFGSMemory | None = None


def _ravel(tree: PyTree[Array]) -> tuple[Array, Callable[[Array], PyTree[Array]]]:
    """Concatenate the leaves of ``tree`` into one vector and return it with the inverse,
    which restores each leaf's shape and dtype.

    The vector has the leaves' common float type promoted to JAX's default float type, so
    with ``jax_enable_x64`` float32 variables are solved in float64 (optimistix builds parts
    of its L-BFGS state in the default type and cannot mix them with float32), while ``fn``
    still sees float32 leaves."""
    leaves, treedef = jtu.tree_flatten(tree)
    default = jax.dtypes.canonicalize_dtype(jnp.float64)
    dtype = jnp.promote_types(jnp.result_type(*leaves), default)
    if len(leaves) == 1 and leaves[0].ndim == 1 and leaves[0].dtype == dtype:
        return leaves[0], lambda x: jtu.tree_unflatten(treedef, [x])
    shapes = [leaf.shape for leaf in leaves]
    dtypes = [leaf.dtype for leaf in leaves]
    sizes = [leaf.size for leaf in leaves]
    flat = jnp.concatenate([jnp.ravel(leaf).astype(dtype) for leaf in leaves])

    def unravel(x: Array) -> PyTree[Array]:
        out, start = [], 0
        for shape, dt, n in zip(shapes, dtypes, sizes, strict=True):
            out.append(x[start : start + n].reshape(shape).astype(dt))
            start += n
        return jtu.tree_unflatten(treedef, out)

    return flat, unravel


def _silent(**kwargs: Any) -> None:
    """Verbose hook of the solver: prints nothing (module level, so solvers hash equal)."""
    del kwargs


def _has_aux(fn: Callable, y0: PyTree[Array], args: PyTree) -> bool:
    out = jax.eval_shape(fn, y0, args)
    return isinstance(out, tuple | list) and len(out) == 2


@eqx.filter_jit
def minimize(
    fn: Callable[[PyTree[Array], PyTree], Scalar | tuple[Scalar, Any]],
    y0: PyTree[Array],
    args: PyTree = None,
    *,
    method: Method = DEFAULT_METHOD,
    max_steps: int = 30,
    max_evals: int | None = None,
    history: int = 10,
    rtol: float = 1e-9,
    atol: float = 1e-9,
    window: int = 1,
    scale: PyTree[Array] | None = None,
    memory: LBFGSMemory | None = None,
) -> tuple[PyTree[Array], SolveStats]:
    """Minimise ``fn(y, args)`` over a pytree ``y`` with a fixed iteration budget (one stage).

    ``fn`` returns a scalar or ``(scalar, aux)`` (detected from its output structure).
    Methods: ``"strong_wolfe_lbfgs"`` (default, N&W Alg. 7.5 + Alg. 3.5/3.6),
    ``"optx_lbfgs"`` (``optx.LBFGS``, backtracking Armijo), ``"jaxopt_lbfgs_zoom"``
    (``jaxopt.LBFGS(linesearch="zoom")``), ``"optx_bfgs"`` (dense ``optx.BFGS``, backtracking).

    Budget: at most ``max_steps`` accepted steps (L-BFGS iterations) and, for the optimistix
    methods, at most ``max_evals`` evaluations (default ``3 · max_steps + 20``); jaxopt runs
    ``maxiter=max_steps`` with its own per-iteration line-search cap. Stopping: relative loss
    change ``≤ rtol`` over the last ``window`` iterations (never below
    :data:`RESOLUTION_ULPS` machine epsilons of the loss) or gradient max-norm ``≤ atol`` for
    ``strong_wolfe_lbfgs``; optimistix's
    Cauchy test (``|Δy| < atol + rtol|y|`` and ``|Δf| < atol + rtol|f|``) for ``optx_*``;
    gradient 2-norm ``≤ atol`` for jaxopt. The defaults suit the fit's losses (1e2–1e6) and
    poorly scaled variables: only the relative test normally fires.

    ``scale``: optional positive scales, one per element of ``y`` (same structure): the solver
    then works on ``z = y / scale`` (diagonal preconditioning, a change of variables: the
    minimiser is the same, the path and the convergence speed are not; the gradient test is on
    ``∇_z f = scale · ∇_y f``). ``None``: no scaling.

    ``memory``: curvature pairs to start from (:class:`LBFGSMemory`, e.g. the previous
    stage's ``SolveStats.memory``; ``strong_wolfe_lbfgs`` only, ``history`` pairs of the
    variables' size); ``None``: the identity. With ``scale`` the pairs are mapped into the
    scaled variables (``s/scale``, ``t·scale``; ``sᵀt`` unchanged) and back.

    ``history`` is the L-BFGS memory (unused by the dense ``optx_bfgs``). Returns the last
    accepted ``y`` (same structure and dtype as ``y0``) and :class:`SolveStats`. The default
    method is the benchmark winner (``benchmarks/solvers.py``): lowest loss after 30
    iterations with the fewest evaluations on both the stand-in and the real stage objective.

    Dtypes: ``y`` keeps the dtypes of ``y0`` and ``fn`` is called with them; the solver's own
    vectors use the default float type (float64 under ``jax_enable_x64``, where float32
    variables are then solved in float64).

    Traced: ``y0``, ``args``, ``scale``. Static (recompile on change): ``fn``, ``method``,
    ``max_steps``, ``max_evals``, ``history``, ``rtol``, ``atol``, ``window``. Safe under
    ``jax.jit`` and ``jax.vmap``
    (a row that has stopped is frozen while the others run, so ``vmap`` equals per-row solves).
    """
    has_aux = _has_aux(fn, y0, args)
    fn_tree: Callable = fn if has_aux else (lambda y, a: (fn(y, a), None))
    if max_evals is None:
        max_evals = 3 * max_steps + 20
    y0_tree = jtu.tree_map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x, float)), y0)
    # The solvers run on one flat vector: their vector algebra (two-loop recursion, line
    # search, tests) is then one array op instead of one per leaf, which keeps the compiled
    # program small; fn sees the original pytree.
    y0, unravel_y = _ravel(y0_tree)
    if scale is None:
        unravel = unravel_y
    else:
        s = _ravel(jtu.tree_map(lambda a, b: jnp.broadcast_to(a, jnp.shape(b)), scale, y0_tree))[0]
        s = s.astype(y0.dtype)
        y0 = y0 / s
        unravel = lambda x: unravel_y(x * s)  # noqa: E731
    if memory is not None:
        if method != "strong_wolfe_lbfgs":
            raise ValueError(f"memory= needs method 'strong_wolfe_lbfgs', got {method!r}")
        if memory.s.shape != (history, y0.shape[0]):
            raise ValueError(f"memory holds pairs of shape {memory.s.shape}, the solve needs "
                             f"{(history, y0.shape[0])} (history, variables)")  # fmt: skip
        ms, mt = memory.s.astype(y0.dtype), memory.t.astype(y0.dtype)
        if scale is not None:
            ms, mt = ms / s, mt * s
        memory = LBFGSMemory(count=memory.count, s=ms, t=mt)
    fn_aux: Callable = lambda x, a: fn_tree(unravel(x), a)  # noqa: E731

    if method == "jaxopt_lbfgs_zoom":
        import jaxopt  # here, not at import: a comparison method only (0.3 s of start-up)

        solver = jaxopt.LBFGS(
            fun=fn_aux,
            has_aux=True,
            maxiter=max_steps,
            tol=atol,
            history_size=history,
            linesearch="zoom",
            implicit_diff=False,  # no custom_root: fn may close over outer tracers
            unroll=False,  # keep lax.while_loop (early exit), not a masked scan
        )
        y, st = solver.run(y0, args)
        converged = st.error <= atol
        num_steps, num_evals = st.iter_num, st.num_fun_eval
        result = optx.RESULTS.successful
    else:
        if method == "strong_wolfe_lbfgs":
            inner: optx.AbstractMinimiser = StrongWolfeLBFGS(
                rtol=rtol, atol=atol, history_length=history, window=window
            )
        elif method == "optx_lbfgs":
            inner = optx.LBFGS(rtol=rtol, atol=atol, history_length=history)
        elif method == "optx_bfgs":
            inner = optx.BFGS(rtol=rtol, atol=atol)
        else:
            raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
        sol = optx.minimise(
            fn_aux,
            IterationBudget(inner, max_steps),
            y0,
            args,
            has_aux=True,
            max_steps=max_evals,
            throw=False,
            options=None if memory is None else {"memory": memory},
        )
        y = sol.value
        converged = sol.state.terminate
        num_steps = jnp.maximum(sol.state.num_accepted_steps - 1, 0)
        num_evals = sol.stats["num_steps"]
        result = sol.result

    if method == "strong_wolfe_lbfgs":
        # the state holds f and aux of the last accepted iterate (the returned y) and f(y0):
        # no extra evaluation, so each stage carries one copy of fn in the compiled program
        value, initial = _final_values(sol.state, sol.result)
        aux = sol.aux
        memory_out: LBFGSMemory | None = _pairs_of(sol.state)
        if scale is not None:
            memory_out = LBFGSMemory(count=memory_out.count, s=memory_out.s * s,
                                     t=memory_out.t / s)  # fmt: skip
    else:
        memory_out = None
        value, aux = fn_aux(y, args)
        initial = fn_aux(y0, args)[0]
    result = optx.RESULTS.where(jnp.isfinite(value), result, optx.RESULTS.nonfinite)
    y = unravel(y)
    stats = SolveStats(
        value=value,
        initial_value=initial,
        aux=aux,
        num_steps=jnp.asarray(num_steps),
        num_evals=jnp.asarray(num_evals),
        converged=jnp.asarray(converged),
        result=result,
        memory=memory_out,
    )
    return y, stats


def _final_values(state: _SWLBFGSState, result: Any) -> tuple[Array, Array]:
    """``f`` at the last accepted iterate and ``f(y0)`` of a finished
    :class:`StrongWolfeLBFGS` solve, read from its state (no extra evaluation). A non-finite
    first evaluation (``y0`` itself) ends the solve before any state update: ``f_info`` and
    ``f_start`` then hold init's zeros, which must not read as a loss of 0, so both are NaN."""
    unset = (state.num_accepted_steps == 0) & (result == optx.RESULTS.nonfinite)
    return (jnp.where(unset, jnp.nan, state.f_info.f), jnp.where(unset, jnp.nan, state.f_start))


def _pairs_of(state: _SWLBFGSState) -> LBFGSMemory:
    """The curvature pairs of a :class:`StrongWolfeLBFGS` state, in the solver's variables."""
    hus = state.hessian_update_state
    return LBFGSMemory(count=hus.index_start.astype(jnp.int32), s=hus.y_diff_history,
                       t=hus.grad_diff_history)  # fmt: skip


def _same_static(a: Any, b: Any) -> bool:
    """Equal static parts of two solver states (trace-time check): the same tree structure
    and leaves, jaxprs compared by their text."""
    la, ta = jtu.tree_flatten(a)
    lb, tb = jtu.tree_flatten(b)
    pairs = zip(la, lb, strict=True)
    return ta == tb and all(x is y or eqx.tree_equal(x, y) is True or str(x) == str(y)
                            for x, y in pairs)  # fmt: skip


def minimize_stages(
    fn: Callable[[PyTree[Array], PyTree, PyTree], tuple[Scalar, Any]],
    y0: PyTree[Array],
    args: PyTree,
    weights: PyTree[Array],
    *,
    max_steps: int = 30,
    max_evals: int | None = None,
    history: int = 10,
    rtol: float = 1e-9,
    atol: float = 1e-9,
    window: int = 1,
    memory: LBFGSMemory | None = None,
) -> tuple[PyTree[Array], SolveStats, LBFGSMemory | None]:
    """Consecutive stages ``fn(y, args, weights[k])``, ``k = 0 … S−1``, each minimised as
    :func:`minimize` with ``method="strong_wolfe_lbfgs"`` would (N&W Alg. 7.5 with the
    strong-Wolfe search of Alg. 3.5/3.6; the same budget, stopping test and dtypes), stage
    ``k + 1`` starting from stage ``k``'s last accepted ``y`` and, when ``memory`` is given,
    from its curvature pairs (``memory`` itself for stage 0; ``None``: every stage starts from
    the identity).

    The stages run in one ``lax.while_loop`` of single evaluations. Under ``jax.vmap`` a row
    that has met its stage's tolerance begins its next stage at the next evaluation, instead of
    waiting for the slowest row as one :func:`minimize` per stage does: the loop runs
    ``max`` over rows of the evaluations summed over stages, not the sum over stages of the
    per-stage maximum. A row's own arithmetic is that of :func:`minimize` called stage after
    stage (the same values up to the round-off of another compiled program; between stages
    ``y`` passes through its leaves' dtypes as it does there).

    ``weights``: a pytree whose leaves have a leading stage axis ``S`` (traced, indexed per
    evaluation). Returns the last ``y``, the stages' :class:`SolveStats` with a leading ``S``
    axis (their ``memory`` None), and the last stage's :class:`LBFGSMemory` (None when
    ``memory`` is None). Static: ``fn``, the budgets, ``history``, ``rtol``, ``atol``,
    ``window``; ``jit``/``vmap``-safe.
    """
    if max_evals is None:
        max_evals = 3 * max_steps + 20
    n_stages = jtu.tree_leaves(weights)[0].shape[0]
    if n_stages < 1:
        raise ValueError("minimize_stages needs weights with at least one stage (leading axis)")
    at = lambda k: jtu.tree_map(lambda a: a[k], weights)  # noqa: E731
    y0_tree = jtu.tree_map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x, float)), y0)
    flat0, unravel = _ravel(y0_tree)
    reravel = lambda x: _ravel(unravel(x))[0]  # noqa: E731  (through the leaves' dtypes)
    fn_flat = lambda x, a, w: fn(unravel(x), a, w)  # noqa: E731
    solver = IterationBudget(
        StrongWolfeLBFGS(rtol=rtol, atol=atol, history_length=history, window=window), max_steps
    )
    tags: frozenset[object] = frozenset()
    f_struct, aux_struct = jax.eval_shape(lambda x: fn_flat(x, args, at(0)), flat0)
    carry_pairs = memory is not None
    if carry_pairs:
        if memory.s.shape != (history, flat0.shape[0]):
            raise ValueError(f"memory holds pairs of shape {memory.s.shape}, the solve needs "
                             f"{(history, flat0.shape[0])} (history, variables)")  # fmt: skip
        # distinct arrays for s and t (an empty memory may pass one zero array as both): the
        # inverse-Hessian operator closes over them, and one array in two places would give
        # the initial state another static structure than the loop's updates give it
        ms, mt = jax.lax.optimization_barrier(
            (memory.s.astype(flat0.dtype), memory.t.astype(flat0.dtype))
        )
        memory = LBFGSMemory(count=memory.count, s=ms, t=mt)

    def init(k: Array, y: Array, mem: LBFGSMemory | None) -> Any:
        fk = lambda x, a: fn_flat(x, a, at(k))  # noqa: E731
        opts = None if mem is None else {"memory": mem}
        return solver.init(fk, y, args, opts, f_struct, aux_struct, tags)

    def stats(state: Any, aux: Any, done: Array, result: Any, evals: Array) -> SolveStats:
        # as minimize() reads a finished optx.minimise: its state, last aux and verdicts
        result = optx.RESULTS.where(
            (result == optx.RESULTS.successful) & ~done,
            optx.RESULTS.nonlinear_max_steps_reached, result,
        )  # fmt: skip
        value, initial = _final_values(state, result)
        result = optx.RESULTS.where(jnp.isfinite(value), result, optx.RESULTS.nonfinite)
        return SolveStats(value=value, initial_value=initial, aux=aux,
                          num_steps=jnp.maximum(state.num_accepted_steps - 1, 0),
                          num_evals=jnp.asarray(evals), converged=jnp.asarray(state.terminate),
                          result=result)  # fmt: skip

    k0 = jnp.zeros((), jnp.int32)
    state0 = init(k0, flat0, memory)
    dyn0, static = eqx.partition(state0, eqx.is_array)
    aux0 = jtu.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), aux_struct)
    zero = jnp.zeros((), jnp.int32)
    shapes = eqx.filter_eval_shape(stats, state0, aux0, jnp.array(False), optx.RESULTS.successful,
                                   zero)  # fmt: skip
    out0 = jtu.tree_map(lambda s: jnp.zeros((n_stages, *s.shape), s.dtype), shapes)

    def body(c: tuple) -> tuple:
        k, y, dyn, evals, _, out = c
        state = eqx.combine(static, dyn)
        fk = lambda x, a: fn_flat(x, a, at(k))  # noqa: E731
        y1, state1, aux = solver.step(fk, y, args, None, state, tags)
        done, result = solver.terminate(fk, y, args, None, state1, tags)
        result = optx.RESULTS.where(jnp.all(jnp.isfinite(y)), result, optx.RESULTS.nonfinite)
        evals = evals + 1
        stop = done | (result != optx.RESULTS.successful) | (evals >= max_evals)
        st = stats(state1, aux, done, result, evals)
        out = jtu.tree_map(lambda o, s: jnp.where(stop, o.at[k].set(s), o), out, st)
        nxt = stop & (k + 1 < n_stages)
        y1 = jnp.where(nxt, reravel(y1), y1)
        k1 = jnp.where(nxt, k + 1, k)
        fresh = init(k1, y1, _pairs_of(state1) if carry_pairs else None)
        dyn1, static1 = eqx.partition(state1, eqx.is_array)
        fresh_dyn, fresh_static = eqx.partition(fresh, eqx.is_array)
        # the fresh state must have the stepped state's static part (its operator's traced
        # function): the carry keeps ``static``. Jaxprs compare by identity, so by text here.
        assert _same_static(static, static1) and _same_static(static, fresh_static)
        dyn1 = jtu.tree_map(lambda a, b: jnp.where(nxt, a, b), fresh_dyn, dyn1)
        evals = jnp.where(nxt, 0, evals)
        return k1, y1, dyn1, evals, stop & ~nxt, out

    c0 = (k0, flat0, dyn0, zero, jnp.array(False), out0)
    _, y, dyn, _, _, out = jax.lax.while_loop(lambda c: ~c[4], body, c0)
    final = eqx.combine(static, dyn)
    return unravel(y), out, _pairs_of(final) if carry_pairs else None
