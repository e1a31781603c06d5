"""Value tests for what is reported: ``rollout.episode_metrics``, ``evaluate.evaluate`` and
``networks.refresh_output_norm``, each against an independent NumPy reference written here.

Tolerances are float32 rounding bounds, never picked: a float32 sum of n terms is within
``n * eps32 * sum |terms|`` of the exact sum (the standard forward error bound ``gamma_n = n u / (1 - n u)``
with ``u = eps32 / 2``, so ``n * eps32`` covers it for n well below 1 / eps32), and each further
elementary operation adds at most one ``eps32 / 2`` of relative error. The references run in float64,
whose own error is below these bounds by a factor 2^29.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from mcpo_jax.algo.evaluate import evaluate
from mcpo_jax.algo.networks import OutputNorm, init_params, make_networks, refresh_output_norm, value_outputs
from mcpo_jax.algo.rollout import EpisodeStatsBatch, episode_metrics

EPS32 = float(np.finfo(np.float32).eps)
# What an entry holds where it must not be read (``done`` False, weight 0): huge and non-finite values, so
# that reading it in any form (a mask multiplied in instead of selected, a sum over all entries) shows.
GARBAGE = np.array([1e30, -1e30, np.inf, -np.inf, np.nan], np.float32)


def _garbage(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return rng.choice(GARBAGE, size=shape)


def _sum_tol(terms: list[float] | np.ndarray, extra_ops: int = 2) -> float:
    """Float32 error bound of ``sum(terms)`` followed by ``extra_ops`` elementary operations (module docstring)."""
    terms = np.abs(np.asarray(terms, np.float64))
    return (terms.size + extra_ops) * EPS32 * float(terms.sum())


# ----------------------------------------------------------------------------------------------
# episode_metrics


def _ref_episode_metrics(done, ret, unsafe, goal, length, cost) -> dict[str, float]:
    """Plain loop over the [T, N] entries; only the entries where ``done`` count."""
    rets, unsafes, goals, lengths, safe_rets, costs = [], [], [], [], [], []
    T, N = done.shape
    for t in range(T):
        for i in range(N):
            if not done[t, i]:
                continue
            rets.append(float(ret[t, i]))
            unsafes.append(1.0 if unsafe[t, i] else 0.0)
            goals.append(1.0 if goal[t, i] else 0.0)
            lengths.append(float(length[t, i]))
            costs.append(float(cost[t, i]))
            if not unsafe[t, i]:
                safe_rets.append(float(ret[t, i]))

    def mean(xs: list[float]) -> float:
        return sum(xs) / len(xs) if xs else math.nan

    return {"return": mean(rets), "unsafe_prob": mean(unsafes), "safe_return": mean(safe_rets),
            "episode_length": mean(lengths), "goal_prob": mean(goals), "episode_cost": mean(costs),
            "num_episodes": float(len(rets)),
            "_terms": {"return": rets, "unsafe_prob": unsafes, "safe_return": safe_rets, "episode_length": lengths,
                       "goal_prob": goals, "episode_cost": costs, "num_episodes": [1.0] * len(rets)}}


def _batch(seed: int, T: int = 7, N: int = 5, p_done: float = 0.4, p_unsafe: float = 0.35):
    """A hand-built [T, N] stats batch; entries where ``done`` is False hold garbage (huge returns and
    lengths and costs, unsafe and goal set), which ``episode_metrics`` must ignore."""
    rng = np.random.default_rng(seed)
    done = rng.random((T, N)) < p_done
    unsafe_ended = rng.random((T, N)) < p_unsafe
    goal_ended = ~unsafe_ended & (rng.random((T, N)) < 0.6)
    ret_ended = np.where(unsafe_ended, -500.0 + rng.normal(0, 5, (T, N)), rng.normal(-40.0, 10.0, (T, N)))
    len_ended = rng.integers(1, 101, (T, N))
    ret = np.where(done, ret_ended, _garbage(rng, (T, N))).astype(np.float32)
    unsafe = np.where(done, unsafe_ended, True)
    goal = np.where(done, goal_ended, True)
    length = np.where(done, len_ended, 2**30).astype(np.int32)
    cost_ended = rng.exponential(7.0, (T, N)) * (rng.random((T, N)) < 0.7)  # per-step costs summed: >= 0
    cost = np.where(done, cost_ended, _garbage(rng, (T, N))).astype(np.float32)
    return done, ret, unsafe, goal, length, cost


def _stats(done, ret, unsafe, goal, length, cost=None) -> EpisodeStatsBatch:
    cost = np.zeros(np.shape(done), np.float32) if cost is None else cost
    return EpisodeStatsBatch(jnp.asarray(done), jnp.asarray(ret), jnp.asarray(unsafe), jnp.asarray(goal),
                             jnp.asarray(length), jnp.asarray(cost))


def _check_metrics(arrays) -> dict[str, float]:
    ref = _ref_episode_metrics(*arrays)
    got = {k: float(v) for k, v in episode_metrics(_stats(*arrays)).items()}
    assert set(got) == set(ref) - {"_terms"}
    for key, expected in ref.items():
        if key == "_terms":
            continue
        if math.isnan(expected):
            assert math.isnan(got[key]), (key, got[key])
        else:
            # A float32 sum of the counted terms and one division (module docstring).
            assert abs(got[key] - expected) <= _sum_tol(ref["_terms"][key]) / max(len(ref["_terms"][key]), 1), (
                key, got[key], expected)
    return ref


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_episode_metrics_match_a_loop_over_the_ended_episodes(seed):
    arrays = _batch(seed)
    ref = _check_metrics(arrays)
    done, _, unsafe, _, _, _ = arrays
    n, n_unsafe = int(done.sum()), int((done & unsafe).sum())
    # The batch exercises what the checks are about: some ended unsafe, some safe, some did not end.
    assert 0 < n_unsafe < n < done.size
    # safe_return is the mean over the safe episodes, not their sum over all ended ones.
    assert abs(ref["safe_return"] - sum(ref["_terms"]["safe_return"]) / n) > 1.0


def test_episode_metrics_with_no_ended_episode_are_nan():
    done, ret, unsafe, goal, length, cost = _batch(3)
    done = np.zeros_like(done)
    got = {k: float(v) for k, v in episode_metrics(_stats(done, ret, unsafe, goal, length, cost)).items()}
    assert got.pop("num_episodes") == 0.0
    assert all(math.isnan(v) for v in got.values()), got


def test_episode_metrics_safe_return_is_nan_when_every_ended_episode_was_unsafe():
    done, ret, unsafe, goal, length, cost = _batch(4)
    unsafe = np.ones_like(unsafe)
    goal = np.where(done, False, goal)
    ref = _check_metrics((done, ret, unsafe, goal, length, cost))
    assert math.isnan(ref["safe_return"]) and ref["unsafe_prob"] == 1.0 and ref["num_episodes"] > 0


def test_episode_metrics_one_ended_episode_among_garbage():
    """A single ended, safe, goal-reaching episode in a batch of garbage: every metric is its value."""
    T, N = 4, 3
    done = np.zeros((T, N), bool)
    done[2, 1] = True
    ret = _garbage(np.random.default_rng(5), (T, N))
    ret[2, 1] = -17.25
    length = np.full((T, N), 2**30, np.int32)
    length[2, 1] = 23
    unsafe = np.ones((T, N), bool)
    unsafe[2, 1] = False
    goal = np.ones((T, N), bool)
    cost = _garbage(np.random.default_rng(6), (T, N))
    cost[2, 1] = 3.5
    got = {k: float(v) for k, v in episode_metrics(_stats(done, ret, unsafe, goal, length, cost)).items()}
    assert got == {"return": -17.25, "unsafe_prob": 0.0, "safe_return": -17.25, "episode_length": 23.0,
                   "goal_prob": 1.0, "episode_cost": 3.5, "num_episodes": 1.0}


# ----------------------------------------------------------------------------------------------
# evaluate: a deterministic constant-action path, computed by hand in NumPy


def _constant_policy(params, obs):
    """Mean action ``params`` everywhere (log-std 0, unused with ``deterministic=True``)."""
    shape = obs.shape[:-1] + (2,)
    return jnp.broadcast_to(params, shape), jnp.zeros(shape)


def _inside_length(p0, p1, circles, rects, grow: float = 0.0) -> float:
    """Largest length of the segment p0 -> p1 inside one of the closed regions (circles ``(centre, r)`` and
    rectangles ``(low, high)``), each grown by ``grow`` (negative: shrunk). Positive iff the move enters the
    unsafe area with positive length (the docstring's D > 0); the union is not needed for that."""
    d = p1 - p0
    best = 0.0
    for c, r in circles:
        # |p0 + t d - c|^2 = (r + grow)^2: the chord's parameters, clipped to [0, 1].
        f = p0 - c
        A, Bq, C = d @ d, 2 * f @ d, f @ f - (r + grow) ** 2
        disc = Bq * Bq - 4 * A * C
        if A > 0 and disc > 0:
            t0, t1 = (-Bq - math.sqrt(disc)) / (2 * A), (-Bq + math.sqrt(disc)) / (2 * A)
            best = max(best, max(0.0, min(t1, 1.0) - max(t0, 0.0)) * math.sqrt(A))
    for lo, hi in rects:
        # Liang-Barsky: intersect the slabs of the two axes.
        t0, t1 = 0.0, 1.0
        for k in range(2):
            lo_k, hi_k = lo[k] - grow, hi[k] + grow
            if d[k] == 0:
                if not lo_k <= p0[k] <= hi_k:
                    t0, t1 = 1.0, 0.0
            else:
                ta, tb = sorted(((lo_k - p0[k]) / d[k], (hi_k - p0[k]) / d[k]))
                t0, t1 = max(t0, ta), min(t1, tb)
        best = max(best, max(0.0, t1 - t0) * math.sqrt(d @ d))
    return best


def _ref_path(start, goal, goal_radius, bound, max_action, max_steps, action, rho, unsafe_reward,
              circles=(), rects=()) -> dict:
    """The navigation step of the module docstring, looped by hand: ``s' = clip(s + clip(a))``, reward
    ``-||s' - goal||``; the episode ends at the goal disc, at ``max_steps``, or (only with ``rho`` 0 or 1, so
    that it is deterministic) unsafe on the first move with a positive length in the unsafe regions (certain
    with ``rho = 1``), which pays ``unsafe_reward`` instead; an unsafe end wins over the goal. ``robust`` says
    that every decision stays the same with the regions grown or shrunk by 1e-4 and the goal disc's
    margin exceeds 1e-4, far beyond float32 reach (positions are float32 sums of <= 100 unit-scale steps)."""
    assert rho in (0.0, 1.0)
    s = np.asarray(start, np.float64)
    g = np.asarray(goal, np.float64)
    a = np.clip(np.asarray(action, np.float64), -max_action, max_action)
    rewards, robust = [], True
    unsafe = reached = False
    for _ in range(max_steps):
        s2 = np.clip(s + a, -bound, bound)
        if rho == 1.0:
            enters = _inside_length(s, s2, circles, rects) > 0
            robust &= enters == (_inside_length(s, s2, circles, rects, 1e-4) > 0) == (
                _inside_length(s, s2, circles, rects, -1e-4) > 0)
            if enters:
                rewards.append(unsafe_reward)
                unsafe = True
                break
        dist = float(np.linalg.norm(s2 - g))
        robust &= abs(dist - goal_radius) > 1e-4
        rewards.append(-dist)
        s = s2
        if dist <= goal_radius:
            reached = True
            break
    return {"return": sum(rewards), "length": len(rewards), "goal": reached, "unsafe": unsafe, "robust": robust,
            "rewards": rewards}


# (env, overrides, mean action, zero_risk, expected outcome: checked too, so each case tests what it names)
EVAL_CASES = {
    # Straight through the lake (rho 0.25 off with zero_risk) to the goal at step 9 of 100; the action is clipped.
    "lake_goal_zero_risk": ("LakeWorld", {}, (2.0, -2.0), True, "goal"),
    # rho = 1: the first move into the lake (step 3) ends unsafe with certainty and pays -500.
    "lake_unsafe_rho1": ("LakeWorld", {"rho": 1.0}, (2.0, -2.0), False, "unsafe"),
    # zero_risk turns rho = 1 off as well.
    "lake_rho1_zero_risk": ("LakeWorld", {"rho": 1.0}, (2.0, -2.0), True, "goal"),
    # Through the sea to the goal disc at step 11 (not its centre).
    "coast_goal": ("CoastWorld", {}, (0.8, -0.8), True, "goal"),
    # Clipped at y = -5, passes 0.51 from the goal, then stuck in the corner (5, -5): truncated at 40 steps.
    "coast_truncated_at_bound": ("CoastWorld", {"max_steps": 40}, (0.65, -1.7), True, "truncated"),
    # rho = 1 and risks on: the goal (3, 0) at step 4, after which the same action would enter the sea
    # (y <= -3.5) at step 8: flags (or rewards) taken after the end would show.
    "coast_goal_before_the_sea_rho1": ("CoastWorld", {"rho": 1.0, "start": (3.0, 4.0), "goal": (3.0, 0.0)},
                                       (0.0, -1.0), False, "goal"),
}


@pytest.mark.parametrize("case", list(EVAL_CASES))
def test_evaluate_deterministic_constant_action_matches_the_hand_computed_path(case):
    name, overrides, action, zero_risk, outcome = EVAL_CASES[case]
    env, params = envs_jax.make(name, **overrides)
    rho = 0.0 if zero_risk else float(params.rho)
    reg = params.regions
    circles = list(zip(np.asarray(reg.circle_centers, np.float64), np.asarray(reg.circle_radii, np.float64),
                       strict=True))
    rects = list(zip(np.asarray(reg.rect_lows, np.float64), np.asarray(reg.rect_highs, np.float64), strict=True))
    ref = _ref_path(np.asarray(params.start), np.asarray(params.goal), float(params.goal_radius),
                    float(params.bound), float(params.max_action), env.max_steps, action, rho,
                    float(params.unsafe_reward), circles, rects)
    assert ref["robust"]
    assert {"goal": ref["goal"], "unsafe": ref["unsafe"], "truncated": not (ref["goal"] or ref["unsafe"])}[outcome]
    # Well before the limit where the episode ends early, so reward added after the end would show.
    if outcome != "truncated":
        assert ref["length"] <= env.max_steps // 5
    else:
        assert ref["length"] == env.max_steps
    if case == "coast_goal_before_the_sea_rho1":  # the continued path does enter the sea
        cont = _ref_path(np.asarray(params.start), np.array([-4.5, 4.5]), float(params.goal_radius),
                         float(params.bound), float(params.max_action), env.max_steps, action, rho, 0.0, circles,
                         rects)
        assert cont["unsafe"] and cont["length"] == 8

    out = evaluate(env, params, _constant_policy, jnp.asarray(action, jnp.float32), jax.random.PRNGKey(0),
                   num_episodes=3, zero_risk=zero_risk, deterministic=True)
    out = {k: np.asarray(v) for k, v in out.items()}
    assert out["return"].shape == (3,)
    np.testing.assert_array_equal(out["length"], ref["length"])
    np.testing.assert_array_equal(out["goal"], ref["goal"])
    np.testing.assert_array_equal(out["unsafe"], ref["unsafe"])
    # Float32 error of the env's return: after k steps each coordinate of the position is k float32 additions
    # (each rounding by <= u |result| <= u bound, u = eps32 / 2) of a float32-rounded action (<= u max_action
    # per step), so ||s_k error|| <= sqrt(2) k u (bound + max_action); the goal is rounded by <= u |goal|, the
    # norm adds <= 3 u |r_k| and the sum of T rewards <= T u sum |r|. Using eps32 for u doubles every term,
    # which covers the second-order products.
    T = ref["length"]
    drift = math.sqrt(2) * sum(range(1, T + 1)) * (float(params.bound) + float(params.max_action)
                                                  + float(np.abs(np.asarray(params.goal)).max()))
    tol = EPS32 * (drift + (T + 3) * sum(abs(r) for r in ref["rewards"]))
    np.testing.assert_allclose(out["return"], ref["return"], rtol=0, atol=tol)


# ----------------------------------------------------------------------------------------------
# refresh_output_norm


HIDDEN, K, B, OBS_DIM = (8, 6), 4, 64, 3
MIN_SIGMA = 1e-2


@pytest.fixture(scope="module")
def refresh_setup():
    rng = np.random.default_rng(7)
    nets = make_networks(HIDDEN, 2, value_outputs=K)
    vparams = init_params(nets, jax.random.PRNGKey(3), OBS_DIM)["value"]
    # Make the output layer's bias non-zero so that every term of the rescaled bias matters.
    out = vparams["params"]["out"]
    vparams = {"params": dict(vparams["params"], out={"kernel": out["kernel"],
                                                       "bias": jnp.asarray(rng.normal(0, 0.5, K), jnp.float32)})}
    norm = OutputNorm(mu=jnp.asarray([3.0, -20.0, 0.5, 7.0], jnp.float32),
                      sigma=jnp.asarray([2.0, 5.0, 0.3, 1.5], jnp.float32))
    # Per output: 0: weights 0/1; 1: fractional weights; 2: a spread below min_sigma (the floor binds);
    # 3: no weight at all (keeps the old statistics).
    targets = np.stack([rng.normal(-60.0, 15.0, B), rng.normal(40.0, 4.0, B),
                        25.0 + rng.normal(0.0, 1e-4, B), rng.normal(0.0, 1.0, B)], axis=1)
    weights = np.stack([(rng.random(B) < 0.5).astype(np.float64), rng.random(B) * (rng.random(B) < 0.7),
                        (rng.random(B) < 0.6).astype(np.float64), np.zeros(B)], axis=1)
    targets = np.where(weights > 0, targets, _garbage(rng, (B, K))).astype(np.float32)
    x = jnp.asarray(rng.uniform(-1, 1, (32, OBS_DIM)), jnp.float32)
    return nets, vparams, norm, targets, weights.astype(np.float32), x


def _ref_stats(targets, weights, old: OutputNorm) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Weighted mean and (population) std per output over the positive-weight entries only, in float64."""
    mu, sigma, scale = np.zeros(K), np.zeros(K), []
    for k in range(K):
        keep = weights[:, k] > 0
        w, t = weights[keep, k].astype(np.float64), targets[keep, k].astype(np.float64)
        if w.sum() == 0:
            mu[k], sigma[k] = float(old.mu[k]), float(old.sigma[k])
            scale.append(0.0)
            continue
        mu[k] = np.sum(w * t) / w.sum()
        sigma[k] = max(math.sqrt(np.sum(w * (t - mu[k]) ** 2) / w.sum()), MIN_SIGMA)
        scale.append(float(np.sum(w * np.abs(t)) / w.sum()))
    return mu, sigma, scale


def test_refresh_output_norm_statistics_are_the_weighted_target_statistics(refresh_setup):
    nets, vparams, norm, targets, weights, _ = refresh_setup
    _, new = refresh_output_norm(vparams, norm, jnp.asarray(targets), jnp.asarray(weights), min_sigma=MIN_SIGMA)
    mu_ref, sigma_ref, scale = _ref_stats(targets, weights, norm)
    mu, sigma = np.asarray(new.mu, np.float64), np.asarray(new.sigma, np.float64)
    for k in range(K):
        # mu: two float32 sums of B terms (numerator, weights) and a division, relative to the mean |t|.
        tol_mu = 2 * (B + 2) * EPS32 * scale[k]
        assert abs(mu[k] - mu_ref[k]) <= tol_mu, (k, mu[k], mu_ref[k])
        # var is a float32 sum of B terms w (t - mu)^2 (a few ops each) over the float32 sum of weights. With
        # the float32 mu = mu + d, the weighted sum of (t - mu - d)^2 is var + d^2 (the cross term vanishes),
        # so var's error is <= (2 B + 8) eps32 var + d^2, and the square root halves the relative part:
        # |sigma error| <= (B + 5) eps32 sigma + d^2 / (2 sigma). The floor is a float32(min_sigma).
        tol_sigma = (B + 5) * EPS32 * sigma_ref[k] + tol_mu**2 / (2 * sigma_ref[k])
        assert abs(sigma[k] - sigma_ref[k]) <= tol_sigma, (k, sigma[k], sigma_ref[k])
    # The cases exercise what they name.
    assert sigma[2] == np.float32(MIN_SIGMA)  # the floor binds (the spread of output 2 is about 1e-4)
    assert mu[3] == float(norm.mu[3]) and sigma[3] == float(norm.sigma[3])  # no weight: old statistics kept


def test_refresh_output_norm_preserves_the_denormalised_outputs(refresh_setup):
    nets, vparams, norm, targets, weights, x = refresh_setup
    new_params, new = refresh_output_norm(vparams, norm, jnp.asarray(targets), jnp.asarray(weights),
                                          min_sigma=MIN_SIGMA)
    before = np.asarray(value_outputs(nets, vparams, norm, x), np.float64)
    after = np.asarray(value_outputs(nets, new_params, new, x), np.float64)
    # The statistics moved (by 20 to 60 in mu, so an error in the rescaling would show) ...
    assert np.all(np.abs(np.asarray(new.mu[:3]) - np.asarray(norm.mu[:3])) > 20.0)
    # ... yet the outputs agree to float32 rounding. Bound: the output layer is a dot product of H = 6
    # tanh units (|h| <= 1), so its pre-activation y satisfies |y| <= sum |W| + |b|; the rescaled kernel,
    # bias and de-normalisation add <= 8 more operations. Every term's magnitude is at most
    # |mu_old| + |mu_new| + sigma_old (sum |W| + |b|) (both sides of the identity), hence the tolerance.
    out = vparams["params"]["out"]
    raw = np.abs(np.asarray(out["kernel"], np.float64)).sum(0) + np.abs(np.asarray(out["bias"], np.float64))
    scale = (np.abs(np.asarray(norm.mu, np.float64)) + np.abs(np.asarray(new.mu, np.float64))
             + np.asarray(norm.sigma, np.float64) * raw)
    tol = 2 * (HIDDEN[-1] + 8) * EPS32 * scale
    assert np.all(np.abs(after - before) <= tol), (np.abs(after - before).max(0), tol)
