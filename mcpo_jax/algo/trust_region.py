r"""Trust-region machinery of CPO / MCPO: flat parameters, Fisher-vector products, conjugate gradient,
the closed-form CPO step (paper Section 4.3, Eqs. 9-12) and a vectorised backtracking line search.

Everything here is pure JAX, jittable and vmappable, and branch-free: data-dependent choices are made with
``jnp.where`` and every loop has a fixed iteration count, so a batch of seeds can be ``vmap``-ed without any
``while_loop`` running until the slowest lane finishes.

Derivation of the CPO step (ascent convention)
==============================================

Notation.  ``x = theta' - theta_k`` is the proposed change of the flat policy parameters, ``g`` the gradient
of the reward surrogate (to be *increased*), ``b`` the gradient of the cost surrogate,
``c = J_C(pi_k) - (1 - delta)`` (Eq. 10's ``d``), ``H`` the (damped) Fisher matrix, positive definite.  The
linearised problem (Eq. 9) is

    max_x  g.x    s.t.   c + b.x <= 0,     0.5 x.Hx <= kappa.

With ``q = g.H^-1 g``, ``r = g.H^-1 b``, ``s = b.H^-1 b`` (all from CG solves, ``hinv_g = H^-1 g``,
``hinv_b = H^-1 b``) and ``A = q - r^2/s >= 0`` (Cauchy-Schwarz in the ``H^-1`` inner product),
``B = 2 kappa - c^2/s``.

Geometry.  Over the trust region the linear constraint ranges over ``c +- sqrt(2 kappa s)``, so
``B >= 0``  <=>  ``|c| <= sqrt(2 kappa s)``:

* ``c < 0`` and ``B < 0``: every point of the region is feasible (case 3);
* ``c < 0`` and ``B >= 0``: the plane ``c + b.x = 0`` cuts the region, ``x = 0`` is feasible (case 2);
* ``c >= 0`` and ``B >= 0``: the current policy is infeasible but the region holds feasible points (case 1);
* ``c >= 0`` and ``B < 0``: no point of the region is feasible (case 0).

Lagrangian (multipliers ``lam >= 0`` for the trust region, ``nu >= 0`` for the cost)::

    L(x, lam, nu) = g.x - nu (c + b.x) - lam (0.5 x.Hx - kappa).

Stationarity in ``x``: ``g - nu b - lam H x = 0``, i.e. (Eq. 11)

    x(lam, nu) = (1/lam) H^-1 (g - nu b) = (hinv_g - nu hinv_b) / lam.

Substituting gives the dual function, to be *minimised* over ``lam, nu >= 0``::

    D(lam, nu) = (q - 2 nu r + nu^2 s) / (2 lam) - nu c + lam kappa,

equivalently ``max -D``, which is Eq. 10 (the paper writes the region as ``KL <= kappa`` with another
scaling of ``lam``).  For fixed ``lam``, ``dD/dnu = (nu s - r)/lam - c = 0`` gives the optimal multiplier

    nu*(lam) = max(0, lam c + r) / s.

Note the ``+ r``: in the ascent convention ``r = g.H^-1 b``.  The reference codes work in descent form with
the loss gradient ``-g``, where ``r_desc = -r`` and the formula reads ``(lam c - r_desc)/s``; plugging an
ascent ``r`` into the descent formulas (the known library bug) flips the sign of ``r`` in cases 1 and 2.

Eliminating ``nu`` splits ``lam >= 0`` into two intervals.  Where ``lam c + r > 0`` (``nu* > 0``) a short
computation (``nu^2 s - 2 nu r = (lam^2 c^2 - r^2)/s``) gives

    f_a(lam) = -D = -0.5 (A/lam + B lam) + r c / s,        maximiser sqrt(A/B),

and where ``lam c + r <= 0`` (``nu* = 0``)

    f_b(lam) = -D = -0.5 (q/lam + 2 kappa lam),             maximiser sqrt(q / (2 kappa)).

With the threshold ``t = -r/c``:

* ``c < 0``:  ``Lambda_a = [0, t]`` (non-empty only if ``r > 0``),  ``Lambda_b = [t, inf)`` (clipped at 0);
* ``c > 0``:  ``Lambda_a = [t, inf)`` (clipped at 0),  ``Lambda_b = [0, t]`` (non-empty only if ``r <= 0``);
* ``c = 0``:  ``nu* > 0`` iff ``r > 0`` for every ``lam``: ``Lambda_a = [0, inf)`` if ``r > 0``, else
  ``Lambda_b = [0, inf)``.

The reduced dual ``f(lam) = -min_nu D`` is concave and equals ``f_a`` on ``Lambda_a`` and ``f_b`` on
``Lambda_b``, so its maximiser is the better of ``lam_a = Proj(sqrt(A/B), Lambda_a)`` and
``lam_b = Proj(sqrt(q/2kappa), Lambda_b)`` (an empty interval scores ``-inf``):
``lam* = lam_a`` if ``f_a(lam_a) >= f_b(lam_b)`` else ``lam_b``.  A tie at the shared end ``lam = t`` gives
the same step either way; the only other ties are degenerate: with ``g = 0`` and ``c >= 0`` both scores are 0
and the tie to ``lam_a`` yields the smallest-KL feasible point ``-(c/s) hinv_b``, while with ``g = 0`` and
``c < 0`` ``Lambda_a`` is empty and the step is ``x = 0``.

The step.  With ``nu* = (lam c + r)/s`` the step (Eq. 11) rearranges into an ``H``-orthogonal split

    x_a = (hinv_g - (r/s) hinv_b) / lam  -  (c/s) hinv_b,

the second term being the smallest-KL point of the plane ``c + b.x = 0`` and the first the component of the
natural gradient along the plane; ``c + b.x_a = 0`` and ``0.5 x_a.H x_a = A/(2 lam^2) + c^2/(2s) = kappa`` at
``lam = sqrt(A/B)``.  This form stays finite and correct when ``g -> 0`` (then ``x_a -> -(c/s) hinv_b``).  On
``Lambda_b`` the step is the scaled natural gradient ``x_b = hinv_g / lam``.

Cases 3 and 4 (the whole region feasible / no cost gradient): TRPO step, ``lam = sqrt(q/2kappa)``, ``nu = 0``,
``x = sqrt(2 kappa / q) hinv_g``.  Case 0 (Eq. 12): the minimiser of ``b.x`` over the region,
``x = -sqrt(2 kappa / s) hinv_b``, reported as ``lam = 0``, ``nu = sqrt(2 kappa / s)``.

Decisions
---------
* "b ~ 0" is tested as ``s <= eps`` (``s = b.H^-1 b`` is the quantity every formula divides by, and
  ``sqrt(2 kappa s)`` bounds how much the linearised cost can change inside the region).  With ``c < 0`` this
  is case 4 (TRPO step).
* ``c >= 0`` and ``s <= eps``: infeasible and no direction reduces the cost measurably; the step is ``x = 0``,
  labelled case 0, ``lam = nu = 0`` (a recovery step along a numerically zero gradient would be noise).
* Denominators are guarded with ``eps`` and square roots take clamped non-negative arguments, so degenerate
  inputs (``g = 0``, ``b = 0``, ``q = 0``, ``s = 0``) give finite outputs.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from mcpo_jax.algo.ops.vmap_cond import run_if

Array = jax.Array

__all__ = [
    "flatten",
    "fisher_vector_product",
    "conjugate_gradient",
    "cpo_direction",
    "line_search",
    "CASE_INFEASIBLE",
    "CASE_RECOVERY",
    "CASE_DUAL",
    "CASE_TRPO",
    "CASE_NO_COST_GRAD",
]

# Case labels, numbered as in the reference CPO code.
CASE_INFEASIBLE = 0  # c >= 0, no feasible point in the trust region: pure cost descent (Eq. 12)
CASE_RECOVERY = 1  # c >= 0, feasible points exist: dual solution (Eqs. 10-11)
CASE_DUAL = 2  # c < 0, the constraint plane cuts the trust region: dual solution (Eqs. 10-11)
CASE_TRPO = 3  # c < 0, the whole trust region is feasible: TRPO step
CASE_NO_COST_GRAD = 4  # c < 0, cost gradient ~ 0: TRPO step

_BIG = 1e30  # stands in for +inf as an interval end (finite in float32)


def flatten(params) -> tuple[Array, Callable]:
    """Flatten a pytree to one vector: ``(flat, unravel)`` (``jax.flatten_util.ravel_pytree``)."""
    return ravel_pytree(params)


def fisher_vector_product(
    dist_fn: Callable[[Array], Any], theta_k: Array, kl_of_dist: Callable[[Any, Any], Array],
    damping: float | Array,
) -> Callable[[Array], Array]:
    """``v -> (H + damping I) v`` for the Fisher ``H`` at ``theta_k``, in the Gauss-Newton form ``J^T M J``.

    ``dist_fn(theta_flat)`` gives the per-sample distribution parameters (a pytree, e.g. ``(mean, log_std)``),
    ``kl_of_dist(dist_k, dist)`` the mean KL between them, ``J`` the Jacobian of ``dist_fn`` at ``theta_k`` and
    ``M`` the Hessian of ``kl_of_dist(dist_k, .)`` at ``dist_k``.  The chain rule gives the Hessian of the KL
    in ``theta`` as ``J^T M J`` plus a term weighted by the KL's gradient in the distribution parameters,
    which is zero at ``dist_k`` (the KL is minimal there), so at ``theta_k`` this is the Hessian of the mean KL
    (the tests check it against the jvp of the KL's gradient and the dense Hessian).  It is cheaper than
    that jvp form: the network
    is linearised once (``jax.linearize`` keeps its tanh derivatives), and each product is one linear forward
    pass, an elementwise ``M``, and one transposed pass, instead of differentiating ``grad`` through the
    network again in every conjugate-gradient iteration.
    """
    dist_k, jvp_fn = jax.linearize(dist_fn, theta_k)
    dist_k = jax.lax.stop_gradient(dist_k)
    vjp_fn = jax.linear_transpose(jvp_fn, theta_k)
    grad_kl = jax.grad(lambda d: kl_of_dist(dist_k, d))

    def fvp(v: Array) -> Array:
        _, m_u = jax.jvp(grad_kl, (dist_k,), (jvp_fn(v),))
        return vjp_fn(m_u)[0] + damping * v

    return fvp


def conjugate_gradient(
    avp: Callable[[Array], Array], b: Array, iters: int, residual_tol: float = 1e-10,
    curvature_tol: float = 1e-6,
) -> Array:
    """Solve ``A x = b`` for symmetric positive (semi-)definite ``A`` given as ``avp(v) = A v``.

    Runs exactly ``iters`` iterations (``lax.fori_loop``, static count) from ``x = 0``.  Once the squared
    residual ``r.r`` drops to ``residual_tol`` or below, or a search direction has
    ``p.Ap <= curvature_tol * p.p`` (a singular direction of a PSD matrix), the remaining iterations leave
    the state unchanged.  Every division is
    guarded, so ``b = 0`` returns 0 and a singular ``A`` with ``b`` in its range returns a finite solution.
    Used for ``H^-1 g`` and ``H^-1 b`` in Eqs. 10-12.
    """
    b = jnp.asarray(b)
    dtype = b.dtype
    tol = jnp.asarray(residual_tol, dtype)

    def body(_, carry):
        x, r, p, rs, active = carry
        ap = avp(p)
        pap = jnp.vdot(p, ap)
        # Curvature relative to |p|^2: a direction along which A is singular (p.Ap > 0 only by rounding)
        # stops the iteration instead of sending x to ~1e13. With damping, p.Ap >= damping |p|^2 always.
        ok = active & (pap > curvature_tol * jnp.vdot(p, p))
        alpha = jnp.where(ok, rs / jnp.where(ok, pap, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * ap
        rs_new = jnp.vdot(r, r)
        cont = ok & (rs_new > tol)
        beta = jnp.where(cont, rs_new / jnp.where(rs > 0, rs, 1.0), 0.0)
        p = jnp.where(cont, r + beta * p, p)
        rs = jnp.where(ok, rs_new, rs)
        return x, r, p, rs, cont

    rs0 = jnp.vdot(b, b)
    init = (jnp.zeros_like(b), b, b, rs0, rs0 > tol)
    x, *_ = jax.lax.fori_loop(0, iters, body, init)
    return x.astype(dtype)


def _dual_step(hinv_g: Array, hinv_b: Array, q_pos: Array, r: Array, c: Array, s_safe: Array, two_kappa: Array,
               a_coef: Array, b_coef: Array, lam_trpo: Array, eps: Array) -> tuple[Array, Array, Array]:
    """The dual solution of Eqs. 10-11 (cases 1 and 2 of :func:`cpo_direction`): ``(x, lam, nu)``, the better of
    the two branches (the plane active, ``lam c + r > 0``; or not) on their admissible ranges of lambda."""
    c_nz = c != 0
    t_raw = -r / jnp.where(c_nz, c, 1.0)
    t = jnp.where(c_nz, jnp.clip(t_raw, 0.0, _BIG), jnp.where(r > 0, 0.0, _BIG))
    neg = c < 0
    lo_a, hi_a = jnp.where(neg, 0.0, t), jnp.where(neg, t, _BIG)
    lo_b, hi_b = jnp.where(neg, t, 0.0), jnp.where(neg, _BIG, t)
    a_valid = (c > 0) | (r > 0)  # {lam >= 0 : lam c + r > 0} non-empty
    b_valid = neg | (r <= 0)  # {lam >= 0 : lam c + r <= 0} non-empty

    lam_a = jnp.clip(jnp.sqrt(a_coef / jnp.maximum(b_coef, eps)), lo_a, hi_a)
    lam_b = jnp.clip(lam_trpo, lo_b, hi_b)
    f_a = -0.5 * (a_coef / jnp.maximum(lam_a, eps) + b_coef * lam_a) + r * c / s_safe
    f_b = -0.5 * (q_pos / jnp.maximum(lam_b, eps) + two_kappa * lam_b)
    f_a = jnp.where(a_valid, f_a, -jnp.inf)
    f_b = jnp.where(b_valid, f_b, -jnp.inf)
    pick_a = f_a >= f_b

    lam_dual = jnp.where(pick_a, lam_a, lam_b)
    nu_dual = jnp.where(pick_a, jnp.maximum(lam_a * c + r, 0.0) / s_safe, 0.0)
    x_a = (hinv_g - (r / s_safe) * hinv_b) / jnp.maximum(lam_a, eps) - (c / s_safe) * hinv_b
    x_b = hinv_g / jnp.maximum(lam_b, eps)
    x_dual = jnp.where(pick_a, x_a, x_b)
    return x_dual, lam_dual, nu_dual


def cpo_direction(
    hinv_g: Array,
    hinv_b: Array,
    q: Array,
    r: Array,
    s: Array,
    c: Array,
    kappa: Array,
    eps: float = 1e-8,
) -> tuple[Array, dict[str, Array]]:
    """Closed-form solution of the linearised CPO problem (Eq. 9) via its dual (Eqs. 10-11) or Eq. 12.

    Ascent convention: solves ``max g.x  s.t.  c + b.x <= 0,  0.5 x.Hx <= kappa`` for
    ``x = theta' - theta_k``, given ``hinv_g = H^-1 g``, ``hinv_b = H^-1 b``, ``q = g.H^-1 g``,
    ``r = g.H^-1 b``, ``s = b.H^-1 b`` and ``c = J_C(pi_k) - (1 - delta)``.  See the module docstring for the
    derivation and the degenerate-case decisions.  Inputs may be any float dtype; the result takes their
    common dtype.

    Returns ``(x, info)`` with ``info = {"lam", "nu", "case"}``; ``case`` (int32) is 4 (``s <= eps``,
    ``c < 0``: TRPO step), 3 (``c < 0``, region feasible: TRPO step), 2 (``c < 0``, plane cuts region: dual),
    1 (``c >= 0``, recovery possible: dual), 0 (``c >= 0``, infeasible: Eq. 12, or ``x = 0`` if ``s <= eps``).
    """
    hinv_g = jnp.asarray(hinv_g)
    hinv_b = jnp.asarray(hinv_b)
    dtype = jnp.result_type(hinv_g, hinv_b, q, r, s, c, kappa)
    hinv_g = hinv_g.astype(dtype)
    hinv_b = hinv_b.astype(dtype)
    q, r, s, c, kappa = (jnp.asarray(v, dtype) for v in (q, r, s, c, kappa))
    eps = jnp.asarray(eps, dtype)

    q_pos = jnp.maximum(q, 0.0)
    s_pos = jnp.maximum(s, 0.0)
    s_safe = jnp.maximum(s_pos, eps)
    two_kappa = jnp.maximum(2.0 * kappa, eps)
    b_zero = s_pos <= eps
    infeasible_side = c >= 0

    a_coef = jnp.maximum(q_pos - r * r / s_safe, 0.0)  # A = q - r^2/s
    b_coef = two_kappa - c * c / s_safe  # B = 2 kappa - c^2/s

    case = jnp.where(
        infeasible_side,
        jnp.where(b_zero | (b_coef < 0), CASE_INFEASIBLE, CASE_RECOVERY),
        jnp.where(b_zero, CASE_NO_COST_GRAD, jnp.where(b_coef < 0, CASE_TRPO, CASE_DUAL)),
    ).astype(jnp.int32)

    # --- TRPO step (cases 3, 4) -----------------------------------------------------------------------------
    lam_trpo = jnp.sqrt(q_pos / two_kappa)
    x_trpo = jnp.sqrt(two_kappa / jnp.maximum(q_pos, eps)) * hinv_g

    # --- dual (cases 1, 2) ----------------------------------------------------------------------------------
    x_dual, lam_dual, nu_dual = _dual_step(hinv_g, hinv_b, q_pos, r, c, s_safe, two_kappa, a_coef, b_coef, lam_trpo,
                                           eps)

    # --- infeasible (case 0, Eq. 12) ------------------------------------------------------------------------
    nu_rec = jnp.where(b_zero, 0.0, jnp.sqrt(two_kappa / s_safe))
    x_rec = -nu_rec * hinv_b

    is_trpo = (case == CASE_TRPO) | (case == CASE_NO_COST_GRAD)
    is_dual = (case == CASE_DUAL) | (case == CASE_RECOVERY)
    x = jnp.where(is_trpo, x_trpo, jnp.where(is_dual, x_dual, x_rec))
    lam = jnp.where(is_trpo, lam_trpo, jnp.where(is_dual, lam_dual, 0.0))
    nu = jnp.where(is_trpo, 0.0, jnp.where(is_dual, nu_dual, nu_rec))
    return x, {"lam": lam, "nu": nu, "case": case}


#: Candidates in the first stage of the line search; later stages hold as many, then twice that, ...
FIRST_STAGE = 2


def line_search_stages(num_steps: int, first: int = FIRST_STAGE) -> list[int]:
    """Stage boundaries of the line search: ``[0, first, 2 first, 4 first, 8 first, ..., num_steps]``
    (stage sizes ``first, first, 2 first, ...``, the last one cut at ``num_steps``); ``[0, num_steps]`` when
    ``first >= num_steps``. ``first`` must be >= 1."""
    if isinstance(first, bool) or not isinstance(first, int) or first < 1:
        raise ValueError(f"first must be an integer >= 1, got {first!r}")
    if first >= num_steps:
        return [0, num_steps]
    bounds, size = [0, first], first
    while bounds[-1] < num_steps:
        bounds.append(min(num_steps, bounds[-1] + size))
        size *= 2
    return bounds


def line_search(
    theta_k: Array,
    x: Array,
    evaluate: Callable[[Array], tuple[Array, Array, Array]],
    *,
    surr_k: Array,
    cost_k: Array,
    c: Array,
    kappa: Array,
    case: Array,
    num_steps: int = 10,
    decay: float = 0.8,
) -> tuple[Array, dict[str, Array]]:
    """Backtracking line search on the step of Eq. 11 / Eq. 12, candidates evaluated together (vmapped).

    Candidates ``theta_k + decay^j x`` for ``j = 0..num_steps-1`` (flat parameter vectors) are evaluated with
    ``jax.vmap(evaluate)``, where ``evaluate(theta) -> (surr, cost_surr, kl)`` are scalars.  Candidate ``j``
    passes when ``surr``, ``cost_surr``, ``kl`` and its parameters are all finite, ``kl <= kappa``,
    ``cost_surr - cost_k <= max(-c, 0)`` and - only in the feasible cases 2, 3, 4 - ``surr - surr_k >= 0``.
    The first passing candidate is taken; if none passes, ``theta_k`` is returned unchanged.

    Returns ``(theta_new, info)``: ``accepted`` (bool), ``step_frac`` (``decay^j`` of the taken step, 0 if
    none), ``index`` (``j`` or -1), and ``kl``, ``surr_improvement``, ``cost_change`` of the taken step (0 if
    none).  The acceptance mask is computed once and only read afterwards.

    The candidates are evaluated in stages (:func:`line_search_stages`: 2, 2, 4, 8, ... candidates) and a
    stage only when no candidate of the earlier ones passed (``vmap_cond.run_if``: under vmap, only when
    that holds for some batch member). The candidate taken is the one an evaluation of all candidates at
    once would pick (tested); the work is what the stages up to the first passing candidate need.
    """
    theta_k = jnp.asarray(theta_k)
    x = jnp.asarray(x, theta_k.dtype)
    fracs = jnp.asarray(decay, theta_k.dtype) ** jnp.arange(num_steps, dtype=theta_k.dtype)
    cands = theta_k[None, :] + fracs[:, None] * x[None, :]
    need_improve = (case == CASE_DUAL) | (case == CASE_TRPO) | (case == CASE_NO_COST_GRAD)

    def passes(surr, cost, kl, cands):
        finite = jnp.isfinite(surr) & jnp.isfinite(cost) & jnp.isfinite(kl) & jnp.all(jnp.isfinite(cands), axis=1)
        ok_surr = jnp.where(need_improve, surr - surr_k >= 0, True)
        return finite & (kl <= kappa) & ok_surr & (cost - cost_k <= jnp.maximum(-c, 0.0))

    bounds = line_search_stages(num_steps)
    outs, oks = [], []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if not oks:
            out = jax.vmap(evaluate)(cands[a:b])
        else:
            # NaN when an earlier candidate passed: these fail the finiteness test and are never taken.
            out = run_if(~jnp.any(jnp.concatenate(oks)), jax.vmap(evaluate), cands[a:b])
        outs.append(out)
        oks.append(passes(*out, cands[a:b]))
    surr, cost, kl = (jnp.concatenate(parts) for parts in zip(*outs, strict=True))
    d_surr = surr - surr_k
    d_cost = cost - cost_k
    ok = passes(surr, cost, kl, cands)

    accepted = jnp.any(ok)
    idx = jnp.argmax(ok)  # first True (0 when none; masked below)
    theta_new = jnp.where(accepted, cands[idx], theta_k)
    zero = jnp.zeros((), theta_k.dtype)
    info = {
        "accepted": accepted,
        "step_frac": jnp.where(accepted, fracs[idx], zero),
        "index": jnp.where(accepted, idx, -1).astype(jnp.int32),
        "kl": jnp.where(accepted, kl[idx], zero),
        "surr_improvement": jnp.where(accepted, d_surr[idx], zero),
        "cost_change": jnp.where(accepted, d_cost[idx], zero),
    }
    return theta_new, info
