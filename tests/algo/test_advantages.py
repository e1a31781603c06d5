"""gae / masked_gae / masked_mc against plain-loop references written from design.md; invariance; jit/vmap."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcpo_jax.algo.advantages import gae, masked_gae, masked_mc

GAMMA, LAM = 0.97, 0.9


def make_segment(seed, T=30, N=6, unsafe_reward=0.0, p_end=0.15):
    """A random time-major segment with goal ends, unsafe ends, truncations and a cut in every env.

    Per env, episodes follow each other; each ends at a goal, unsafe, a truncation (rarely a goal at the time
    limit, i.e. terminated and truncated) or runs past the segment end (the cut). next_values[t] is
    values[t+1] inside an episode and an independent "V(final_obs)" value where the episode ended or at the
    cut.
    """
    rng = np.random.default_rng(seed)
    term = np.zeros((T, N), bool)
    trunc = np.zeros((T, N), bool)
    unsafe = np.zeros((T, N), bool)
    for i in range(N):
        t = int(rng.integers(0, 4))  # the segment may start mid-episode
        while True:
            t += int(rng.geometric(p_end)) - 1
            if t >= T - 1:  # the last episode is cut (still running at T - 1)
                break
            kind = rng.choice(["goal", "unsafe", "trunc", "goal_trunc"], p=[0.35, 0.35, 0.25, 0.05])
            term[t, i] = kind in ("goal", "unsafe", "goal_trunc")
            unsafe[t, i] = kind == "unsafe"
            trunc[t, i] = kind in ("trunc", "goal_trunc")
            t += 1
    done = term | trunc
    rewards = rng.normal(size=(T, N))
    rewards[unsafe] = unsafe_reward
    values = rng.normal(size=(T, N))
    next_values = np.empty((T, N))
    next_values[:-1] = values[1:]
    final = done.copy()
    final[-1] = True
    next_values[final] = rng.normal(size=final.sum()) * 3.0
    return dict(
        rewards=rewards,
        values=values,
        next_values=next_values,
        terminated=term,
        truncated=trunc,
        done=done,
        unsafe=unsafe,
    )


def _check_mix(seg):
    assert (seg["terminated"] & ~seg["unsafe"]).any() and seg["unsafe"].any()
    assert (seg["truncated"] & ~seg["terminated"]).any()
    assert (~seg["done"][-1]).any()  # at least one episode is cut by the segment end


# ----------------------------------------------------------------------------------------------- references


def ref_gae(seg, gamma, lam, masked):
    r, v, nv = seg["rewards"], seg["values"], seg["next_values"]
    T, N = r.shape
    adv = np.zeros((T, N))
    for i in range(N):
        nxt = 0.0  # A_T = 0
        for t in reversed(range(T)):
            if masked and seg["unsafe"][t, i]:
                delta = 0.0
            else:
                boot = 0.0 if seg["terminated"][t, i] else gamma * nv[t, i]
                delta = r[t, i] + boot - v[t, i]
            carry = 0.0 if seg["done"][t, i] else gamma * lam * nxt
            adv[t, i] = delta + carry
            nxt = adv[t, i]
    return adv


def ref_masked_mc(seg, gamma):
    r, v, nv = seg["rewards"], seg["values"], seg["next_values"]
    T, N = r.shape
    adv, w = np.zeros((T, N)), np.zeros((T, N))
    for i in range(N):
        for t in range(T):
            g, disc, s = 0.0, 1.0, t
            while True:
                if seg["unsafe"][s, i]:
                    g = None  # the episode ends unsafe inside the segment: dismissed
                    break
                g += disc * r[s, i]
                if seg["terminated"][s, i]:
                    break
                if seg["truncated"][s, i] or s == T - 1:
                    g += disc * gamma * nv[s, i]
                    break
                disc *= gamma
                s += 1
            if g is not None:
                adv[t, i], w[t, i] = g - v[t, i], 1.0
    return adv, w


def _args(seg):
    return seg["rewards"], seg["values"], seg["next_values"], seg["terminated"], seg["done"]


# ----------------------------------------------------------------------------------------------- tests


@pytest.mark.parametrize("seed,T,N", [(0, 30, 6), (1, 47, 5), (2, 23, 8)])
def test_gae_and_masked_gae_match_loop(seed, T, N):
    seg = make_segment(seed, T, N, unsafe_reward=-50.0)
    _check_mix(seg)
    got = np.asarray(gae(*_args(seg), gamma=GAMMA, lam=LAM))
    np.testing.assert_allclose(got, ref_gae(seg, GAMMA, LAM, masked=False), rtol=1e-5, atol=1e-4)
    got_m = np.asarray(masked_gae(*_args(seg), seg["unsafe"], gamma=GAMMA, lam=LAM))
    np.testing.assert_allclose(got_m, ref_gae(seg, GAMMA, LAM, masked=True), rtol=1e-5, atol=1e-4)
    assert np.all(got_m[seg["unsafe"]] == 0.0)
    assert not np.allclose(got, got_m)


def test_gae_float_masks_and_lambda_limits():
    seg = make_segment(3)
    fl = {k: seg[k].astype(np.float32) for k in ("terminated", "done", "unsafe")}
    a_bool = masked_gae(*_args(seg), seg["unsafe"], gamma=GAMMA, lam=LAM)
    a_float = masked_gae(
        seg["rewards"],
        seg["values"],
        seg["next_values"],
        fl["terminated"],
        fl["done"],
        fl["unsafe"],
        gamma=GAMMA,
        lam=LAM,
    )
    np.testing.assert_array_equal(np.asarray(a_bool), np.asarray(a_float))
    # lam = 0: the one-step TD residual.
    td = seg["rewards"] + GAMMA * np.where(seg["terminated"], 0.0, seg["next_values"]) - seg["values"]
    np.testing.assert_allclose(np.asarray(gae(*_args(seg), gamma=GAMMA, lam=0.0)), td, rtol=1e-5, atol=1e-5)
    # lam = 1: GAE(1) is the (bootstrapped) Monte Carlo advantage; it agrees with masked_mc where kept.
    mc, w = masked_mc(
        seg["rewards"],
        seg["values"],
        seg["next_values"],
        seg["terminated"],
        seg["truncated"],
        seg["done"],
        seg["unsafe"],
        gamma=GAMMA,
    )
    g1 = np.asarray(gae(*_args(seg), gamma=GAMMA, lam=1.0))
    keep = np.asarray(w) == 1
    np.testing.assert_allclose(g1[keep], np.asarray(mc)[keep], rtol=1e-4, atol=1e-4)


def test_gae_ignores_next_value_at_terminal_steps():
    seg = make_segment(4)
    nv = seg["next_values"].copy()
    nv[seg["terminated"]] = np.nan
    a = np.asarray(
        gae(seg["rewards"], seg["values"], nv, seg["terminated"], seg["done"], gamma=GAMMA, lam=LAM)
    )
    np.testing.assert_allclose(a, ref_gae(seg, GAMMA, LAM, masked=False), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("seed,T,N", [(5, 30, 6), (6, 41, 7)])
def test_masked_mc_matches_loop(seed, T, N):
    seg = make_segment(seed, T, N, unsafe_reward=-50.0)
    _check_mix(seg)
    adv, w = masked_mc(
        seg["rewards"],
        seg["values"],
        seg["next_values"],
        seg["terminated"],
        seg["truncated"],
        seg["done"],
        seg["unsafe"],
        gamma=GAMMA,
    )
    ref_a, ref_w = ref_masked_mc(seg, GAMMA)
    np.testing.assert_array_equal(np.asarray(w), ref_w)
    np.testing.assert_allclose(np.asarray(adv), ref_a, rtol=1e-5, atol=1e-4)
    assert 0 < ref_w.sum() < ref_w.size


@pytest.mark.parametrize("unsafe_reward", [-500.0, -5000.0, math.nan, -math.inf])
def test_masked_estimators_invariant_to_unsafe_reward(unsafe_reward):
    base = make_segment(7, unsafe_reward=0.0)
    seg = dict(base, rewards=np.where(base["unsafe"], unsafe_reward, base["rewards"]))
    for s in (base, seg):
        s["rewards"] = s["rewards"].astype(np.float32)

    def run_all(s):
        m = masked_gae(*_args(s), s["unsafe"], gamma=GAMMA, lam=LAM)
        mc = masked_mc(
            s["rewards"],
            s["values"],
            s["next_values"],
            s["terminated"],
            s["truncated"],
            s["done"],
            s["unsafe"],
            gamma=GAMMA,
        )
        return [np.asarray(x) for x in (m, *mc)]

    for a, b in zip(run_all(base), run_all(seg), strict=True):
        assert np.all(np.isfinite(b))
        assert a.tobytes() == b.tobytes()
    # Plain GAE does see the unsafe reward.
    g0 = np.asarray(gae(*_args(base), gamma=GAMMA, lam=LAM))
    g1 = np.asarray(gae(*_args(seg), gamma=GAMMA, lam=LAM))
    assert not np.array_equal(g0, g1)


def test_jit_and_vmap_match_loop():
    segs = [make_segment(s, 25, 5, unsafe_reward=-10.0) for s in (8, 9, 10)]
    stack = {k: np.stack([s[k] for s in segs]) for k in segs[0]}
    gammas = jnp.array([0.9, 0.97, 0.99])

    @jax.jit
    @functools.partial(jax.vmap, in_axes=(0, 0, 0, 0, 0, 0, 0, 0))
    def both(r, v, nv, te, tr, d, u, g):
        return (
            gae(r, v, nv, te, d, gamma=g, lam=LAM),
            masked_gae(r, v, nv, te, d, u, gamma=g, lam=LAM),
            masked_mc(r, v, nv, te, tr, d, u, gamma=g),
        )

    out = both(
        stack["rewards"],
        stack["values"],
        stack["next_values"],
        stack["terminated"],
        stack["truncated"],
        stack["done"],
        stack["unsafe"],
        gammas,
    )
    for b, seg in enumerate(segs):
        g = float(gammas[b])
        np.testing.assert_allclose(np.asarray(out[0][b]), ref_gae(seg, g, LAM, False), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(np.asarray(out[1][b]), ref_gae(seg, g, LAM, True), rtol=1e-5, atol=1e-4)
        ref_a, ref_w = ref_masked_mc(seg, g)
        np.testing.assert_allclose(np.asarray(out[2][0][b]), ref_a, rtol=1e-5, atol=1e-4)
        np.testing.assert_array_equal(np.asarray(out[2][1][b]), ref_w)
