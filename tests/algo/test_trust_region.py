"""Tests of mcpo_jax.algo.trust_region against independent references.

* FVP (the ``J^T M J`` form) against the jvp of the KL's gradient (the Hessian-vector-product form, written
  here as the reference) and the dense Hessian (jax.hessian) of a hand-written Gaussian-policy KL.
* CG against numpy.linalg.solve.
* The closed-form CPO step (Eqs. 9-12) against scipy SLSQP solutions of the same QP, on random problems
  that cover all five cases, plus the known wrong-sign-of-r bug as a regression.
* The staged line search on synthetic surrogates against a plain NumPy loop that evaluates every candidate
  and takes the first passing one.

Float64 comparisons run inside ``jax.enable_x64(True)`` so the rest of the test session keeps float32.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from mcpo_jax.algo import trust_region as tr


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


# ------------------------------------------------------------------------------------------------------------
# flatten / Fisher-vector product
# ------------------------------------------------------------------------------------------------------------


def _init_policy(seed, dtype):
    rng = np.random.default_rng(seed)
    shapes = {
        "w1": ((3, 4), 0.7),
        "b1": ((4,), 0.1),
        "w2": ((4, 2), 0.7),
        "b2": ((2,), 0.1),
        "log_std": ((2,), 0.2),
    }
    return {k: (rng.normal(size=shape) * scale).astype(dtype) for k, (shape, scale) in shapes.items()}


def _policy(params, obs):
    h = jnp.tanh(obs @ params["w1"] + params["b1"])
    mean = h @ params["w2"] + params["b2"]
    return mean, jnp.broadcast_to(params["log_std"], mean.shape)


def _kl_diag_gauss(mu0, logstd0, mu1, logstd1):
    """KL(N0 || N1) for diagonal Gaussians, summed over action dimensions."""
    var0, var1 = jnp.exp(2 * logstd0), jnp.exp(2 * logstd1)
    return jnp.sum(logstd1 - logstd0 + (var0 + (mu0 - mu1) ** 2) / (2 * var1) - 0.5, axis=-1)


def test_flatten_roundtrip():
    params = _init_policy(0, np.float32)
    flat, unravel = tr.flatten(params)
    assert flat.shape == (3 * 4 + 4 + 4 * 2 + 2 + 2,)
    back = unravel(flat)
    for k in params:
        np.testing.assert_array_equal(np.asarray(back[k]), np.asarray(params[k]))


def _hvp_reference(kl_fn, theta, v, damping):
    """The Hessian-vector-product form of the Fisher-vector product (the form the library used before
    ``fisher_vector_product`` became ``J^T M J``): the jvp of the KL's gradient, plus damping."""
    return jax.jvp(jax.grad(kl_fn), (theta,), (v,))[1] + damping * v


def _kl_of_dist(d_k, d):
    return jnp.mean(_kl_diag_gauss(d_k[0], d_k[1], d[0], d[1]))


@pytest.mark.usefixtures("x64")
def test_fvp_matches_the_hessian_vector_product_and_the_dense_hessian_at_theta_k():
    """J^T M J from one linearisation (``fisher_vector_product``) equals, at theta_k, the jvp of the KL's
    gradient and the dense Hessian of the KL (the KL's gradient in the distribution parameters vanishes
    there), for several vectors and under vmap; the Fisher there is PSD and non-trivial."""
    params = _init_policy(1, np.float64)
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(16, 3))
    theta_k, unravel = tr.flatten(params)
    n = theta_k.shape[0]
    vs = rng.normal(size=(3, n))
    damping = 0.1

    @jax.jit
    def compute(theta_k, vs):
        dist = lambda theta: _policy(unravel(theta), obs)
        d_k = dist(theta_k)
        kl_fn = lambda theta: _kl_of_dist(d_k, dist(theta))
        fvp = tr.fisher_vector_product(dist, theta_k, _kl_of_dist, damping)
        return {"kl0": kl_fn(theta_k), "grad0": jax.grad(kl_fn)(theta_k), "h": jax.hessian(kl_fn)(theta_k),
                "fvp": jax.vmap(fvp)(vs), "fvp0": fvp(vs[0]),
                "hvp": jax.vmap(lambda v: _hvp_reference(kl_fn, theta_k, v, damping))(vs)}

    out = {k: np.asarray(val) for k, val in compute(theta_k, vs).items()}
    assert abs(float(out["kl0"])) < 1e-14
    np.testing.assert_allclose(out["grad0"], 0.0, atol=1e-12)
    dense = vs @ out["h"].T + damping * vs
    np.testing.assert_allclose(out["hvp"], dense, rtol=1e-10, atol=1e-12)  # the reference itself
    np.testing.assert_allclose(out["fvp"], out["hvp"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out["fvp"], dense, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out["fvp0"], out["fvp"][0], rtol=1e-12, atol=1e-14)
    assert np.linalg.eigvalsh(out["h"]).min() > -1e-10 and np.abs(out["h"]).max() > 1e-2


@pytest.mark.usefixtures("x64")
def test_fvp_at_another_point_is_that_points_fisher_not_the_hessian_from_theta_k():
    """Built at theta_p (old policy pi_{theta_p}), the product is the Hessian of KL(pi_{theta_p} || pi) there
    (the reference jvp form from the same old policy), which differs from the Hessian at theta_p of the KL
    from the *fixed* pi_{theta_k}: the Gauss-Newton form is only the KL's Hessian at the old policy."""
    params = _init_policy(3, np.float64)
    rng = np.random.default_rng(4)
    obs = rng.normal(size=(16, 3))
    theta_k, unravel = tr.flatten(params)
    n = theta_k.shape[0]
    v = rng.normal(size=n)
    theta_p = np.asarray(theta_k) + 0.3 * rng.normal(size=n)
    damping = 0.05

    @jax.jit
    def compute(theta_k, theta_p, v):
        dist = lambda theta: _policy(unravel(theta), obs)
        kl_from_k = lambda theta: _kl_of_dist(dist(theta_k), dist(theta))
        kl_from_p = lambda theta: _kl_of_dist(dist(theta_p), dist(theta))
        return {"fvp_p": tr.fisher_vector_product(dist, theta_p, _kl_of_dist, damping)(v),
                "hvp_p": _hvp_reference(kl_from_p, theta_p, v, damping),
                "h_from_k": jax.hessian(kl_from_k)(theta_p), "h_from_p": jax.hessian(kl_from_p)(theta_p)}

    out = {k: np.asarray(val) for k, val in compute(theta_k, theta_p, v).items()}
    np.testing.assert_allclose(out["hvp_p"], out["h_from_p"] @ v + damping * v, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out["fvp_p"], out["hvp_p"], rtol=1e-10, atol=1e-12)
    assert not np.allclose(out["fvp_p"], out["h_from_k"] @ v + damping * v, rtol=1e-3)
    assert not np.allclose(out["h_from_k"], out["h_from_p"])


def test_fvp_float32_matches_the_hessian_vector_product():
    """In float32 (as in training) the two forms agree to float32 rounding, and a traced damping works."""
    params = _init_policy(5, np.float32)
    rng = np.random.default_rng(6)
    obs = jnp.asarray(rng.normal(size=(64, 3)), jnp.float32)
    theta_k, unravel = tr.flatten(params)
    vs = jnp.asarray(rng.normal(size=(4, theta_k.shape[0])), jnp.float32)

    @jax.jit
    def compute(theta_k, vs, damping):
        dist = lambda theta: _policy(unravel(theta), obs)
        d_k = dist(theta_k)
        kl_fn = lambda theta: _kl_of_dist(d_k, dist(theta))
        fvp = tr.fisher_vector_product(dist, theta_k, _kl_of_dist, damping)
        return jax.vmap(fvp)(vs), jax.vmap(lambda v: _hvp_reference(kl_fn, theta_k, v, damping))(vs)

    got, want = compute(theta_k, vs, jnp.float32(0.1))
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------------------------------
# conjugate gradient
# ------------------------------------------------------------------------------------------------------------


def _cg_dense(a, b, iters, residual_tol=1e-10):
    return tr.conjugate_gradient(lambda v: a @ v, b, iters, residual_tol)


_cg_dense_jit = jax.jit(_cg_dense, static_argnums=(2,))


@pytest.mark.usefixtures("x64")
def test_cg_matches_numpy_solve():
    # Systems of dimension 2..30 in one vmapped call: each is embedded as blockdiag(A, I) with b padded by
    # zeros, which leaves CG's Krylov iterates (and the solution) in the first block unchanged.
    dims = [2, 3, 5, 8, 13, 21, 30]
    pad = max(dims)
    rng = np.random.default_rng(0)
    systems, a_pad, b_pad = [], [], []
    for n in dims:
        m = rng.normal(size=(n, n))
        a = m @ m.T / n + 0.5 * np.eye(n)
        b = rng.normal(size=n)
        systems.append((a, b))
        ap = np.eye(pad)
        ap[:n, :n] = a
        a_pad.append(ap)
        b_pad.append(np.pad(b, (0, pad - n)))
    a_pad, b_pad = jnp.asarray(np.stack(a_pad)), jnp.asarray(np.stack(b_pad))
    solve = jax.jit(jax.vmap(lambda a, b, tol: _cg_dense(a, b, 3 * pad, tol), in_axes=(0, 0, None)))
    x_tight = np.asarray(solve(a_pad, b_pad, 1e-24))
    x_default = np.asarray(solve(a_pad, b_pad, 1e-10))
    for i, (a, b) in enumerate(systems):
        n = b.size
        assert np.all(x_tight[i, n:] == 0)
        np.testing.assert_allclose(x_tight[i, :n], np.linalg.solve(a, b), rtol=1e-8, atol=1e-10)
        # default tolerance is on r.r: the residual is small in absolute terms
        assert np.linalg.norm(a @ x_default[i, :n] - b) <= 1e-4


@pytest.mark.usefixtures("x64")
def test_cg_extra_iterations_are_noops():
    # residual_tol = 0: after convergence the loop must still be NaN-free (0/0 guarded) and keep the solution.
    rng = np.random.default_rng(7)
    m = rng.normal(size=(3, 3))
    a = m @ m.T + np.eye(3)
    b = rng.normal(size=3)
    x = np.asarray(_cg_dense_jit(jnp.asarray(a), jnp.asarray(b), 200, 0.0))
    assert np.all(np.isfinite(x))
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-9)


def test_cg_zero_rhs_gives_zero():
    a = jnp.eye(4) * 2.0
    x = _cg_dense_jit(a, jnp.zeros(4), 10)
    assert np.all(np.asarray(x) == 0.0)
    x0 = _cg_dense_jit(a, jnp.zeros(4), 10, 0.0)
    assert np.all(np.asarray(x0) == 0.0)


@pytest.mark.usefixtures("x64")
def test_cg_singular_psd_with_rhs_in_range():
    rng = np.random.default_rng(11)
    n, k = 8, 4
    m = rng.normal(size=(n, k))
    a = m @ m.T  # rank 4, PSD
    b = a @ rng.normal(size=n)
    for tol in (1e-24, 0.0):
        x = np.asarray(_cg_dense_jit(jnp.asarray(a), jnp.asarray(b), 40, tol))
        assert np.all(np.isfinite(x))
        np.testing.assert_allclose(a @ x, b, atol=1e-8 * np.linalg.norm(b))


def test_cg_vmap_float32():
    rng = np.random.default_rng(3)
    mats = rng.normal(size=(5, 6, 6)).astype(np.float32)
    a = np.einsum("bij,bkj->bik", mats, mats) / 6 + np.eye(6, dtype=np.float32)
    b = rng.normal(size=(5, 6)).astype(np.float32)
    xs = jax.vmap(lambda ai, bi: _cg_dense(ai, bi, 12))(jnp.asarray(a), jnp.asarray(b))
    for i in range(5):
        np.testing.assert_allclose(np.asarray(xs[i]), np.linalg.solve(a[i], b[i]), rtol=1e-3, atol=1e-4)


# ------------------------------------------------------------------------------------------------------------
# CPO step: independent references
# ------------------------------------------------------------------------------------------------------------

_cpo_jit = jax.jit(tr.cpo_direction)


def _classify(h, b, c, kappa):
    """Independent case label from the support function of the ellipsoid {0.5 x.Hx <= kappa}."""
    if not np.any(b):
        return 4 if c < 0 else 0
    reach = np.sqrt(2 * kappa * b @ np.linalg.solve(h, b))  # max_{region} b.x = -min_{region} b.x
    if c < 0:
        return 3 if c + reach <= 0 else 2
    return 0 if c - reach > 0 else 1


def _region_starts(h, kappa, rng, count):
    chol = np.linalg.cholesky(h)  # h = L L^T ; x = L^-T y has x.Hx = |y|^2
    starts = [np.zeros(h.shape[0])]
    for _ in range(count):
        y = rng.normal(size=h.shape[0])
        y *= rng.uniform(0.1, 0.9) * np.sqrt(2 * kappa) / np.linalg.norm(y)
        starts.append(np.linalg.solve(chol.T, y))
    return starts


def _slsqp(objective_vec, h, kappa, lin, rng, n_starts=1):
    """Maximise objective_vec.x s.t. 0.5 x.Hx <= kappa and (if lin = (b, c)) c + b.x <= 0, by SLSQP."""
    cons = [{"type": "ineq", "fun": lambda x: kappa - 0.5 * x @ h @ x, "jac": lambda x: -(h @ x)}]
    if lin is not None:
        bb, cc = lin
        cons.append({"type": "ineq", "fun": lambda x: -(cc + bb @ x), "jac": lambda x: -bb})
    best, best_val = None, -np.inf
    for x0 in _region_starts(h, kappa, rng, n_starts):
        res = minimize(
            lambda x: -objective_vec @ x,
            x0,
            jac=lambda x: -objective_vec,
            method="SLSQP",
            constraints=cons,
            options={"ftol": 1e-15, "maxiter": 500},
        )
        x = res.x
        viol = 0.5 * x @ h @ x - kappa
        if lin is not None:
            viol = max(viol, lin[1] + lin[0] @ x)
        if viol <= 1e-10 and objective_vec @ x > best_val:
            best, best_val = x, objective_vec @ x
    assert best is not None, "SLSQP found no feasible point"
    return best


def _reference_step(h, g, b, c, kappa, rng):
    label = _classify(h, b, c, kappa)
    if label == 0:
        if not np.any(b):
            return None, label  # no reference: decided x = 0
        return _slsqp(-b, h, kappa, None, rng), label  # min b.x over the region
    lin = (b, c) if np.any(b) else None
    return _slsqp(g, h, kappa, lin, rng), label


def _make_problem(rng, target, n=None):
    n = int(rng.integers(2, 11)) if n is None else n
    m = rng.normal(size=(n, n))
    h = m @ m.T / n + 0.2 * np.eye(n)
    g = rng.normal(size=n)
    kappa = float(np.exp(rng.uniform(np.log(1e-3), np.log(0.1))))
    if target == 4:
        b = np.zeros(n)
    elif target == 2:  # mostly aligned with g so the plane binds
        b = rng.uniform(-0.5, 2.0) * g + 0.5 * rng.normal(size=n)
    else:
        b = rng.normal() * g + rng.normal(size=n)
    s = b @ np.linalg.solve(h, b)
    reach = np.sqrt(2 * kappa * s)
    if target == 4:
        c = -rng.uniform(0.01, 1.0)
    elif target == 3:
        c = -reach * rng.uniform(1.2, 3.0)
    elif target == 2:
        c = -reach * rng.uniform(0.05, 0.9)
    elif target == 1:
        c = 0.0 if rng.uniform() < 0.15 else reach * rng.uniform(0.0, 0.9)
    else:
        c = reach * rng.uniform(1.2, 3.0)
    return h, g, b, float(c), kappa


def _quantities(h, g, b):
    hinv_g, hinv_b = np.linalg.solve(h, g), np.linalg.solve(h, b)
    return hinv_g, hinv_b, g @ hinv_g, g @ hinv_b, b @ hinv_b


def _call(h, g, b, c, kappa, flip_r=False):
    hinv_g, hinv_b, q, r, s = _quantities(h, g, b)
    if flip_r:
        r = -r
    x, info = _cpo_jit(hinv_g, hinv_b, q, r, s, c, kappa)
    return np.asarray(x), {k: np.asarray(v) for k, v in info.items()}


def _check_against_ref(h, g, b, c, kappa, x, x_ref, label):
    """Return a list of failure messages (empty when x is the QP solution)."""
    errs = []
    if 0.5 * x @ h @ x > kappa * (1 + 1e-4):
        errs.append(f"KL {0.5 * x @ h @ x} > {kappa}")
    if label != 0 and c + b @ x > 1e-6:
        errs.append(f"linear constraint violated: {c + b @ x}")
    if x_ref is None:
        if np.any(x != 0):
            errs.append("expected x = 0")
    elif np.linalg.norm(x - x_ref) > 1e-4 * np.linalg.norm(x_ref):
        errs.append(f"x differs from SLSQP: rel {np.linalg.norm(x - x_ref) / np.linalg.norm(x_ref)}")
    return errs


_PAD = 10
_cpo_batch = jax.jit(jax.vmap(tr.cpo_direction))


def _solve_padded(rows):
    """One vmapped call for problems of different dimension: zero-padding hinv_g, hinv_b to _PAD entries
    leaves the step's first n entries unchanged (q, r, s are scalars) and its padding zero."""
    cols = [
        np.stack([np.pad(row[0], (0, _PAD - row[0].size)) for row in rows]),
        np.stack([np.pad(row[1], (0, _PAD - row[1].size)) for row in rows]),
    ]
    cols += [np.array([row[k] for row in rows]) for k in range(2, 7)]
    xs, infos = _cpo_batch(*cols)
    xs = np.asarray(xs)
    infos = {k: np.asarray(v) for k, v in infos.items()}
    out = []
    for i, row in enumerate(rows):
        n = row[0].size
        assert np.all(xs[i, n:] == 0)
        out.append((xs[i, :n], {k: v[i] for k, v in infos.items()}))
    return out


@pytest.fixture(scope="module")
def battery():
    rng = np.random.default_rng(2024)
    probs = []
    for target in (0, 1, 2, 3, 4):
        for _ in range(45):
            h, g, b, c, kappa = _make_problem(rng, target)
            x_ref, label = _reference_step(h, g, b, c, kappa, rng)
            probs.append(dict(h=h, g=g, b=b, c=c, kappa=kappa, x_ref=x_ref, label=label))
    with jax.enable_x64(True):
        rows = [(*_quantities(p["h"], p["g"], p["b"]), p["c"], p["kappa"]) for p in probs]
        flipped = [(*row[:3], -row[3], *row[4:]) for row in rows]
        for p, (x, info), (x_flip, _) in zip(probs, _solve_padded(rows), _solve_padded(flipped), strict=True):
            p.update(x=x, info=info, x_flip=x_flip)
    return probs


def test_battery_covers_all_cases(battery):
    labels = np.array([p["label"] for p in battery])
    assert len(battery) >= 200
    for case in range(5):
        assert np.sum(labels == case) >= 20, case


def test_case_labels_match_independent_classification(battery):
    for p in battery:
        assert int(p["info"]["case"]) == p["label"], (p["c"], p["label"], p["info"])


def test_cpo_direction_matches_slsqp(battery):
    failures = []
    for i, p in enumerate(battery):
        errs = _check_against_ref(p["h"], p["g"], p["b"], p["c"], p["kappa"], p["x"], p["x_ref"], p["label"])
        assert np.all(np.isfinite(p["x"]))
        assert all(np.isfinite(v) for v in (p["info"]["lam"], p["info"]["nu"]))
        if errs:
            failures.append((i, p["label"], errs))
    assert not failures, failures[:5]


def test_dual_cases_multipliers_are_kkt(battery):
    """In cases 1-2, x = (H^-1 g - nu H^-1 b)/lam (Eq. 11) with lam, nu >= 0 and complementary slackness."""
    for p in battery:
        if p["label"] not in (1, 2):
            continue
        lam, nu = float(p["info"]["lam"]), float(p["info"]["nu"])
        assert lam > 0 and nu >= 0
        hinv_g, hinv_b, *_ = _quantities(p["h"], p["g"], p["b"])
        np.testing.assert_allclose(p["x"], (hinv_g - nu * hinv_b) / lam, rtol=1e-8, atol=1e-10)
        slack = p["c"] + p["b"] @ p["x"]
        assert nu * abs(slack) <= 1e-8 * (1 + nu)


def test_wrong_sign_of_r_is_caught_by_the_battery(battery):
    dual = [p for p in battery if p["label"] in (1, 2)]
    bad = sum(
        bool(
            _check_against_ref(
                p["h"], p["g"], p["b"], p["c"], p["kappa"], p["x_flip"], p["x_ref"], p["label"]
            )
        )
        for p in dual
    )
    assert bad >= len(dual) // 2, (bad, len(dual))


@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize(
    "g, b, c",
    [
        (np.array([1.0, 0.0]), np.array([1.0, 0.5]), -0.5),  # case 2: TRPO step would break the constraint
        (np.array([1.0, 0.0]), np.array([1.0, 1.0]) / np.sqrt(2), 0.2),  # case 1: recovery with reward pull
        (np.array([1.0, 0.3]), np.array([0.8, -0.6]), 0.1),  # case 1, another angle
    ],
)
def test_wrong_sign_of_r_regression(g, b, c):
    h = np.array([[1.0, 0.2], [0.2, 0.5]])
    kappa = 0.5
    label = _classify(h, b, c, kappa)
    assert label in (1, 2)
    x_ref = _slsqp(g, h, kappa, (b, c), np.random.default_rng(0))
    x, info = _call(h, g, b, c, kappa)
    assert int(info["case"]) == label
    assert _check_against_ref(h, g, b, c, kappa, x, x_ref, label) == []
    x_bad, _ = _call(h, g, b, c, kappa, flip_r=True)
    assert _check_against_ref(h, g, b, c, kappa, x_bad, x_ref, label) != []


def test_float32_steps_are_feasible():
    rng = np.random.default_rng(5)
    probs = [_make_problem(rng, target, n=6) for target in (0, 1, 2, 3, 4) for _ in range(6)]
    qs = [_quantities(h, g, b) for (h, g, b, _, _) in probs]
    cols = [np.stack([q[k] for q in qs]).astype(np.float32) for k in range(5)]
    cols += [np.array([p[3] for p in probs], np.float32), np.array([p[4] for p in probs], np.float32)]
    xs, infos = _cpo_batch(*cols)
    assert xs.dtype == jnp.float32
    for i, (h, _g, b, c, kappa) in enumerate(probs):
        x = np.asarray(xs[i], np.float64)
        assert np.all(np.isfinite(x))
        assert int(infos["case"][i]) == _classify(h, b, c, kappa)
        assert 0.5 * x @ h @ x <= kappa * (1 + 1e-3)
        if _classify(h, b, c, kappa) != 0:
            # float32: the inputs carry ~1e-7 relative error, the constraint holds to that scale
            assert c + b @ x <= 1e-4 * (abs(c) + np.linalg.norm(b) * np.linalg.norm(x))


# ------------------------------------------------------------------------------------------------------------
# CPO step: degenerate inputs, vmap
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("c", [-0.3, 0.0, 0.3])
@pytest.mark.parametrize("kind", ["g0", "b0", "s0", "q0", "all0"])
def test_degenerate_inputs_are_finite(kind, c):
    rng = np.random.default_rng(17)
    n = 4
    m = rng.normal(size=(n, n))
    h = (m @ m.T / n + 0.5 * np.eye(n)).astype(np.float32)
    g = rng.normal(size=n).astype(np.float32)
    b = rng.normal(size=n).astype(np.float32) * 0.05
    if kind in ("g0", "all0"):
        g = np.zeros(n, np.float32)
    if kind in ("b0", "all0"):
        b = np.zeros(n, np.float32)
    hinv_g, hinv_b = np.linalg.solve(h, g), np.linalg.solve(h, b)
    q, r, s = g @ hinv_g, g @ hinv_b, b @ hinv_b
    if kind == "s0":
        s = 0.0
    if kind == "q0":
        q = 0.0
    kappa = 0.01
    scalars = (np.float32(v) for v in (q, r, s, c, kappa))
    x, info = _cpo_jit(hinv_g, hinv_b, *scalars)
    x = np.asarray(x)
    assert np.all(np.isfinite(x))
    assert np.isfinite(float(info["lam"])) and np.isfinite(float(info["nu"]))
    case = int(info["case"])
    assert 0 <= case <= 4
    if kind in ("b0", "s0", "all0"):
        assert case == (4 if c < 0 else 0)
        if c >= 0:
            assert np.all(x == 0)  # decided: infeasible and no cost gradient -> no step
    if kind == "all0":
        assert np.all(x == 0)
    if kind == "g0":
        xh = x.astype(np.float64)
        assert 0.5 * xh @ h @ xh <= kappa * (1 + 1e-3)
        if c < 0:
            assert np.all(x == 0)  # nothing to gain, already feasible
        elif case == 1:
            assert c + b @ xh <= 1e-5  # smallest-KL feasible point
    if kind == "b0" and c < 0:
        np.testing.assert_allclose(x, np.sqrt(2 * kappa / q) * hinv_g, rtol=1e-5)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("ratio", [-0.5, 0.0, 0.5])
def test_zero_reward_gradient_in_dual_cases(dtype, ratio):
    """g = 0 with the plane cutting the region: every feasible x is optimal.  Decided: no step when already
    feasible (case 2), the smallest-KL feasible point -(c/s) H^-1 b when not (case 1)."""
    with jax.enable_x64(dtype == np.float64):
        rng = np.random.default_rng(23)
        n = 4
        m = rng.normal(size=(n, n))
        h = m @ m.T / n + 0.5 * np.eye(n)
        b = rng.normal(size=n)
        hinv_b = np.linalg.solve(h, b)
        s, kappa = b @ hinv_b, 0.01
        c = ratio * np.sqrt(2 * kappa * s)
        args = [np.zeros(n), hinv_b, 0.0, 0.0, s, c, kappa]
        x, info = _cpo_jit(*(np.asarray(a, dtype) for a in args))
        x = np.asarray(x, np.float64)
        assert int(info["case"]) == (2 if c < 0 else 1)
        if c < 0:
            assert np.all(x == 0)
        else:
            tol = 1e-5 if dtype == np.float32 else 1e-12
            np.testing.assert_allclose(x, -(c / s) * hinv_b, rtol=tol, atol=tol)
            assert c + b @ x <= tol and 0.5 * x @ h @ x <= kappa * (1 + tol)


@pytest.mark.usefixtures("x64")
def test_vmap_equals_per_problem_calls():
    rng = np.random.default_rng(99)
    n = 5
    rows = []
    for i in range(30):
        h, g, b, c, kappa = _make_problem(rng, i % 5, n=n)
        rows.append((*_quantities(h, g, b), c, kappa))
    # degenerate rows in the batch too
    z = np.zeros(n)
    rows.append((z, z, 0.0, 0.0, 0.0, 0.1, 0.01))
    rows.append((z, rows[0][1], 0.0, 0.0, rows[0][4], 0.0, 0.01))
    cols = [np.stack([np.asarray(row[k]) for row in rows]) for k in range(7)]
    xs, infos = jax.jit(jax.vmap(tr.cpo_direction))(*cols)
    assert set(np.asarray(infos["case"]).tolist()) == {0, 1, 2, 3, 4}
    for i, row in enumerate(rows):
        x, info = _cpo_jit(*row)
        np.testing.assert_allclose(np.asarray(xs[i]), np.asarray(x), rtol=1e-10, atol=1e-14)
        for k in ("lam", "nu"):
            np.testing.assert_allclose(float(infos[k][i]), float(info[k]), rtol=1e-10, atol=1e-14)
        assert int(infos["case"][i]) == int(info["case"])


# ------------------------------------------------------------------------------------------------------------
# line search
# ------------------------------------------------------------------------------------------------------------


_NO_BAND = (np.inf, np.inf)


def _quad_eval(surr_curv=0.0, cost_slope=0.0, nan_band=_NO_BAND, inf_above=np.inf):
    """Synthetic surrogates along theta[0] = d: surr = d - curv d^2, cost = slope d, kl = 0.5 |theta|^2; the
    surrogate is NaN for d in nan_band and the KL is inf for d > inf_above.  Returned as a parameter vector so
    that one compiled line search serves every test."""
    return jnp.array([surr_curv, cost_slope, *nan_band, inf_above], jnp.float32)


def _evaluate(spec, theta):
    d = theta[0]
    surr = d - spec[0] * d**2
    surr = jnp.where((d > spec[2]) & (d < spec[3]), jnp.nan, surr)
    kl = jnp.where(d > spec[4], jnp.inf, 0.5 * jnp.sum(theta**2))
    return surr, spec[1] * d, kl


@functools.partial(jax.jit, static_argnames="num_steps")
def _ls(spec, theta_k, x, c, kappa, case, num_steps=10):
    evaluate = lambda theta: _evaluate(spec, theta)
    surr_k, cost_k, _ = evaluate(theta_k)
    return tr.line_search(
        theta_k, x, evaluate, surr_k=surr_k, cost_k=cost_k, c=c, kappa=kappa, case=case, num_steps=num_steps,
    )


def _evaluate_np(spec, theta):
    """``_evaluate`` in NumPy (float32, as the library's candidates)."""
    spec = np.asarray(spec, np.float32)
    d = theta[0]
    with np.errstate(invalid="ignore", over="ignore"):
        surr = np.float32(d - spec[0] * d**2)
        surr = np.float32(np.nan) if spec[2] < d < spec[3] else surr
        kl = np.float32(np.inf) if d > spec[4] else np.float32(0.5 * np.sum(theta**2))
        cost = np.float32(spec[1] * d)
    return surr, cost, kl


def _ls_reference(spec, theta_k, x, c, kappa, case, num_steps=10, decay=0.8):
    """The line search as a plain loop: candidate j = theta_k + decay^j x, every candidate evaluated, the
    first passing one taken (finite surrogates, KL and parameters, KL <= kappa, cost rise <= max(-c, 0),
    and in the feasible cases 2-4 no loss of surrogate), theta_k when none passes."""
    theta_k = np.asarray(theta_k, np.float32)
    x = np.asarray(x, np.float32)
    surr_k, cost_k, _ = _evaluate_np(spec, theta_k)
    fracs = np.float32(decay) ** np.arange(num_steps, dtype=np.float32)
    evaluated = []
    for j in range(num_steps):
        with np.errstate(invalid="ignore"):
            cand = (theta_k + fracs[j] * x).astype(np.float32)
        surr, cost, kl = _evaluate_np(spec, cand)
        evaluated.append((cand, surr, cost, kl))
    for j, (cand, surr, cost, kl) in enumerate(evaluated):
        finite = np.isfinite(surr) and np.isfinite(cost) and np.isfinite(kl) and np.all(np.isfinite(cand))
        improve = surr - surr_k >= 0 if case in (2, 3, 4) else True
        if finite and kl <= kappa and improve and cost - cost_k <= max(-c, 0.0):
            return cand, {"accepted": True, "step_frac": fracs[j], "index": j, "kl": kl,
                          "surr_improvement": surr - surr_k, "cost_change": cost - cost_k}
    return theta_k, {"accepted": False, "step_frac": 0.0, "index": -1, "kl": 0.0, "surr_improvement": 0.0,
                     "cost_change": 0.0}


def _assert_matches_reference(theta, info, ref_theta, ref_info):
    assert set(info) == set(ref_info)
    assert bool(info["accepted"]) == ref_info["accepted"]
    assert int(info["index"]) == ref_info["index"]
    np.testing.assert_allclose(np.asarray(theta), ref_theta, rtol=1e-6, atol=1e-7)
    for k in ("step_frac", "kl", "surr_improvement", "cost_change"):
        np.testing.assert_allclose(float(info[k]), float(ref_info[k]), rtol=1e-5, atol=1e-7, err_msg=k)


def _run_ls(spec, x, *, c=-1.0, kappa=10.0, case=2, theta_k=None, num_steps=10):
    """The (staged) line search; every test also checks that it returns the step and info of the plain loop
    that evaluates all candidates and takes the first passing one."""
    theta_k = jnp.zeros(2) if theta_k is None else jnp.asarray(theta_k, jnp.float32)
    args = (spec, theta_k, jnp.asarray(x, jnp.float32), jnp.float32(c), jnp.float32(kappa), jnp.int32(case))
    theta, info = _ls(*args, num_steps=num_steps)
    ref_theta, ref_info = _ls_reference(np.asarray(spec), np.asarray(theta_k), np.asarray(x, np.float32), c, kappa,
                                        case, num_steps)
    _assert_matches_reference(theta, info, ref_theta, ref_info)
    return np.asarray(theta), {k: np.asarray(v) for k, v in info.items()}


def _expect(info, theta, j, x, decay=0.8):
    assert bool(info["accepted"])
    assert int(info["index"]) == j
    np.testing.assert_allclose(float(info["step_frac"]), decay**j, rtol=1e-6)
    np.testing.assert_allclose(theta, decay**j * np.asarray(x), rtol=1e-6)


def test_line_search_first_passing_kl():
    x = [2.0, 0.0]  # kl_j = 2 * 0.64^j <= 0.5 first at j = 4
    theta, info = _run_ls(_quad_eval(), x, kappa=0.5)
    _expect(info, theta, 4, x)
    np.testing.assert_allclose(float(info["kl"]), 2 * 0.64**4, rtol=1e-5)
    np.testing.assert_allclose(float(info["surr_improvement"]), 2 * 0.8**4, rtol=1e-5)
    assert float(info["cost_change"]) == 0.0


def test_line_search_takes_first_not_last_passing():
    # j = 0, 1 fail on KL (> 0.3: 0.5, 0.32), j = 2 passes (0.2048), j = 3 is NaN, j = 4 passes.
    x = [1.0, 0.0]
    theta, info = _run_ls(_quad_eval(nan_band=(0.5, 0.6)), x, kappa=0.3)
    _expect(info, theta, 2, x)


def test_line_search_cost_increase_bound():
    x = [1.0, 0.0]
    # cost rises by d; allowed max(-c, 0) = 0.3 -> first j with 0.8^j <= 0.3 is j = 6
    theta, info = _run_ls(_quad_eval(cost_slope=1.0), x, c=-0.3)
    _expect(info, theta, 6, x)
    np.testing.assert_allclose(float(info["cost_change"]), 0.8**6, rtol=1e-5)
    # c >= 0: the cost may not rise at all -> nothing passes
    theta, info = _run_ls(_quad_eval(cost_slope=1.0), x, c=0.2, case=1)
    assert not bool(info["accepted"]) and int(info["index"]) == -1
    # ... but a cost-reducing step passes at once
    theta, info = _run_ls(_quad_eval(cost_slope=-1.0), x, c=0.2, case=1)
    _expect(info, theta, 0, x)


@pytest.mark.parametrize("case, expected", [(0, 0), (1, 0), (2, 4), (3, 4), (4, 4)])
def test_line_search_surrogate_check_only_in_feasible_cases(case, expected):
    # surr_j = f - 2 f^2 with f = 0.8^j: negative (worse) until f <= 0.5, i.e. j >= 4
    x = [1.0, 0.0]
    c = 0.1 if case in (0, 1) else -0.1
    theta, info = _run_ls(_quad_eval(surr_curv=2.0, cost_slope=-1.0), x, c=c, case=case)
    _expect(info, theta, expected, x)


def test_line_search_rejects_nan_and_inf():
    x = [1.0, 0.0]
    theta, info = _run_ls(_quad_eval(nan_band=(0.45, 2.0)), x)  # NaN surrogate until f <= 0.45 -> j = 4
    _expect(info, theta, 4, x)
    theta, info = _run_ls(_quad_eval(inf_above=0.6), x)  # inf KL until f <= 0.6 -> j = 3 (0.512)
    _expect(info, theta, 3, x)


def test_line_search_non_finite_params_keep_theta_k():
    theta_k = jnp.array([0.3, -0.2])
    for bad in (np.nan, np.inf):
        theta, info = _run_ls(_quad_eval(), [bad, 0.0], theta_k=theta_k)
        np.testing.assert_array_equal(theta, np.asarray(theta_k))
        assert not bool(info["accepted"])


def test_line_search_none_passes_keeps_theta_k():
    theta_k = jnp.array([0.3, -0.2])
    # every candidate's KL is too large
    theta, info = _run_ls(_quad_eval(), [1.0, 1.0], kappa=1e-6, theta_k=theta_k)
    np.testing.assert_array_equal(theta, np.asarray(theta_k))
    assert not bool(info["accepted"])
    assert float(info["step_frac"]) == 0.0 and int(info["index"]) == -1
    for k in ("kl", "surr_improvement", "cost_change"):
        assert float(info[k]) == 0.0


def test_line_search_vmap():
    spec = _quad_eval(cost_slope=1.0)
    kappas = jnp.array([0.5, 0.05, 1e-6, 10.0])
    cs = jnp.array([-10.0, -10.0, -10.0, -0.3])
    zero, x = jnp.zeros(2), jnp.array([1.0, 0.0])
    thetas, infos = jax.vmap(lambda k, c: _ls(spec, zero, x, c, k, jnp.int32(2)))(kappas, cs)
    # kl_j = 0.5 * 0.64^j: kappa 0.5 -> j = 0; 0.05 -> j = 6; 1e-6 -> none;
    # last: cost rise 0.8^j <= 0.3 -> j = 6
    np.testing.assert_array_equal(np.asarray(infos["index"]), [0, 6, -1, 6])
    for i in range(4):
        theta, info = _ls(spec, zero, x, cs[i], kappas[i], jnp.int32(2))
        np.testing.assert_allclose(np.asarray(thetas[i]), np.asarray(theta), rtol=1e-6)
        assert bool(infos["accepted"][i]) == bool(info["accepted"])


@pytest.mark.parametrize("num_steps", [1, 2, 3, 5, 7])
@pytest.mark.parametrize("kappa", [0.5, 0.33, 0.2, 0.05, 1e-6])
def test_line_search_with_every_stage_count_matches_the_plain_loop(num_steps, kappa):
    """Candidate counts below, at and above the first stage (2), with a last stage cut short: the staged
    search takes the candidate the plain loop takes (kl_j = 0.5 * 0.64^j: first passing j = 0, 1, 2, 6 or
    none, so with few candidates also none)."""
    theta, info = _run_ls(_quad_eval(), [1.0, 0.0], kappa=kappa, num_steps=num_steps)
    want = {0.5: 0, 0.33: 1, 0.2: 3, 0.05: 6, 1e-6: -1}[kappa]
    assert int(info["index"]) == (want if want < num_steps else -1)


def test_staged_line_search_under_vmap_matches_each_member_alone():
    """A batch whose members pass at j = 0, 1, 6 or never: the batched staged search gives each member what
    the plain loop and the search of that member alone give it; when every member passes early the later
    candidates are behind a real cond (skipped), not a select."""
    spec = _quad_eval(cost_slope=1.0)
    kappas = jnp.array([0.5, 0.33, 0.05, 1e-6])  # kl_j = 0.5 * 0.64^j: j = 0, 1, 6, none
    cs = jnp.full((4,), -10.0)
    zero, x = jnp.zeros(2), jnp.array([1.0, 0.0])
    batched = lambda k, c: _ls.__wrapped__(spec, zero, x, c, k, jnp.int32(2))
    thetas, infos = jax.jit(jax.vmap(batched))(kappas, cs)
    np.testing.assert_array_equal(np.asarray(infos["index"]), [0, 1, 6, -1])
    for i in range(4):
        theta, info = _ls(spec, zero, x, cs[i], kappas[i], jnp.int32(2))
        np.testing.assert_array_equal(np.asarray(thetas[i]), np.asarray(theta))
        for k in info:
            np.testing.assert_array_equal(np.asarray(infos[k][i]), np.asarray(info[k]), err_msg=k)
        ref = _ls_reference(np.asarray(spec), np.zeros(2), np.asarray(x), float(cs[i]), float(kappas[i]), 2)
        _assert_matches_reference(thetas[i], {k: v[i] for k, v in infos.items()}, *ref)
    assert "cond[" in str(jax.make_jaxpr(jax.vmap(batched))(kappas[:2], cs[:2]))


def test_staged_line_search_evaluates_later_stages_only_when_needed():
    """Counted with a host callback (it receives each stage's candidates, batched): when candidate 0 passes
    only the first stage (2 candidates) is evaluated; when candidate 6 is the first passing one, the stages
    [0, 2), [2, 4), [4, 8) up to and including the one holding it (8 candidates) are, and when none passes
    all 10 are."""
    calls = []

    def evaluate(theta):
        jax.debug.callback(lambda t: calls.append(np.asarray(t).reshape(-1, 2).shape[0]), theta)
        return _evaluate(_quad_eval(), theta)

    @jax.jit
    def search(kappa):
        theta_k = jnp.zeros(2)
        surr_k, cost_k, _ = _evaluate(_quad_eval(), theta_k)
        return tr.line_search(theta_k, jnp.array([1.0, 0.0]), evaluate, surr_k=surr_k, cost_k=cost_k,
                              c=jnp.float32(-1.0), kappa=kappa, case=jnp.int32(2), num_steps=10)

    for kappa, expected in ((0.5, 2), (0.05, 8), (1e-6, 10)):
        calls.clear()
        jax.block_until_ready(search(jnp.float32(kappa)))
        jax.effects_barrier()
        assert sum(calls) == expected, (kappa, calls)


def test_line_search_stages():
    assert tr.FIRST_STAGE == 2
    assert tr.line_search_stages(10) == tr.line_search_stages(10, tr.FIRST_STAGE) == [0, 2, 4, 8, 10]
    assert tr.line_search_stages(10, 1) == [0, 1, 2, 4, 8, 10]
    assert tr.line_search_stages(10, 3) == [0, 3, 6, 10]
    assert tr.line_search_stages(10, 10) == tr.line_search_stages(10, 12) == [0, 10]
    assert tr.line_search_stages(2) == [0, 2] and tr.line_search_stages(1) == [0, 1]
    for n in range(1, 20):
        for first in range(1, n + 2):
            b = tr.line_search_stages(n, first)
            assert b[0] == 0 and b[-1] == n and all(x < y for x, y in zip(b[:-1], b[1:], strict=True))
            sizes = np.diff(b)
            if len(sizes) > 1:  # first, first, 2 first, 4 first, ..., the last one cut at n
                want = [first] + [first * 2**i for i in range(len(sizes) - 1)]
                assert list(sizes[:-1]) == want[:-1] and 0 < sizes[-1] <= want[-1]
