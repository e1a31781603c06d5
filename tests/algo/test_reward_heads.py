"""Reward-head targets / weights against a plain-loop reference from design.md; value from heads; loss;
bit-exact invariance to the unsafe reward; jit / vmap."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcpo_jax.algo.advantages import masked_gae
from mcpo_jax.algo.reward_heads import head_discounts, head_loss, head_targets


def make_segment(seed, T=30, N=6, unsafe_reward=0.0, p_end=0.15):
    """Random time-major segment: goal, unsafe and truncation ends (some at a goal) and a cut in every env."""
    rng = np.random.default_rng(seed)
    term = np.zeros((T, N), bool)
    trunc = np.zeros((T, N), bool)
    unsafe = np.zeros((T, N), bool)
    for i in range(N):
        t = int(rng.integers(0, 4))
        while True:
            t += int(rng.geometric(p_end)) - 1
            if t >= T - 1:
                break
            kind = rng.choice(["goal", "unsafe", "trunc", "goal_trunc"], p=[0.35, 0.35, 0.25, 0.05])
            term[t, i] = kind in ("goal", "unsafe", "goal_trunc")
            unsafe[t, i] = kind == "unsafe"
            trunc[t, i] = kind in ("trunc", "goal_trunc")
            t += 1
    rewards = rng.normal(size=(T, N)).astype(np.float32)
    rewards[unsafe] = unsafe_reward
    old_values = rng.normal(size=(T, N)).astype(np.float32)
    values = rng.normal(size=(T, N)).astype(np.float32)
    next_values = np.concatenate([values[1:], rng.normal(size=(1, N)).astype(np.float32)])
    done = term | trunc
    next_values[done] = rng.normal(size=done.sum())
    assert (term & ~unsafe).any() and unsafe.any() and (trunc & ~term).any() and (~done[-1]).any()
    return dict(
        rewards=rewards,
        terminated=term,
        truncated=trunc,
        unsafe=unsafe,
        old_values=old_values,
        values=values,
        next_values=next_values,
        done=done,
    )


def ref_head_targets(seg, n):
    """Loop over t, i, k straight from the design.md definition."""
    r, v_old = seg["rewards"], seg["old_values"]
    term, trunc, unsafe = seg["terminated"], seg["truncated"], seg["unsafe"]
    T, N = r.shape
    tgt, w = np.zeros((T, N, n + 1), np.float32), np.zeros((T, N, n + 1), np.float32)
    for t in range(T):
        for i in range(N):
            for k in range(n + 1):
                j = t + k
                # first episode end at steps t..j-1 (inside the segment)
                end = next((s for s in range(t, min(j, T)) if term[s, i] or trunc[s, i]), None)
                if end is not None:
                    if term[end, i] and not unsafe[end, i]:  # ended safely (goal) before j
                        tgt[t, i, k], w[t, i, k] = 0.0, 1.0
                    # else unsafe or truncated before j: weight 0
                elif j >= T:
                    pass  # still running at the segment cut: unknown, weight 0
                elif k < n:
                    if not unsafe[j, i]:  # the unsafe step's own reward is masked (Eq. 16)
                        tgt[t, i, k], w[t, i, k] = r[j, i], 1.0
                else:  # bootstrap head: V_old(obs[t + n]) while running
                    tgt[t, i, k], w[t, i, k] = v_old[j, i], 1.0
    return tgt, w


@pytest.mark.parametrize("seed,T,N", [(0, 30, 6), (1, 41, 5)])
@pytest.mark.parametrize("n_kind", ["1", "3", "32", "T+5"])
def test_head_targets_match_loop(seed, T, N, n_kind):
    seg = make_segment(seed, T, N, unsafe_reward=-77.0)
    n = T + 5 if n_kind == "T+5" else int(n_kind)
    tgt, w = head_targets(
        seg["rewards"], seg["terminated"], seg["truncated"], seg["unsafe"], seg["old_values"], n
    )
    assert tgt.shape == w.shape == (T, N, n + 1)
    ref_t, ref_w = ref_head_targets(seg, n)
    np.testing.assert_array_equal(np.asarray(w), ref_w)
    np.testing.assert_array_equal(np.asarray(tgt), ref_t)
    # non-trivial: every kind of entry occurs
    assert (ref_w == 1).any() and (ref_w == 0).any() and ((ref_w == 1) & (ref_t == 0)).any()


def test_head_targets_hand_example():
    # One env, T = 6: step 1 is a goal end, step 3 is unsafe, steps 4..5 run past the cut; n = 2.
    r = np.array([1.0, 2.0, 3.0, -500.0, 5.0, 6.0])[:, None]
    v = np.array([10.0, 20.0, 30.0, 40.0, 50.0, 60.0])[:, None]
    term = np.array([0, 1, 0, 1, 0, 0], bool)[:, None]
    unsafe = np.array([0, 0, 0, 1, 0, 0], bool)[:, None]
    trunc = np.zeros_like(term)
    tgt, w = head_targets(r, term, trunc, unsafe, v, 2)
    tgt, w = np.asarray(tgt)[:, 0], np.asarray(w)[:, 0]
    np.testing.assert_array_equal(w, [[1, 1, 1], [1, 1, 1], [1, 0, 0], [0, 0, 0], [1, 1, 0], [1, 0, 0]])
    np.testing.assert_array_equal(tgt, [[1, 2, 0], [2, 0, 0], [3, 0, 0], [0, 0, 0], [5, 6, 0], [6, 0, 0]])
    # n = 1: the bootstrap of t = 2 is V_old(obs[3]), the state the unsafe transition leaves (weight 1).
    tgt1, w1 = head_targets(r, term, trunc, unsafe, v, 1)
    np.testing.assert_array_equal(np.asarray(w1)[:, 0], [[1, 1], [1, 1], [1, 1], [0, 0], [1, 1], [1, 0]])
    np.testing.assert_array_equal(np.asarray(tgt1)[:, 0], [[1, 20], [2, 0], [3, 40], [0, 0], [5, 60], [6, 0]])


def test_head_targets_float_masks_and_1d():
    seg = make_segment(2)
    args = (seg["rewards"], seg["terminated"], seg["truncated"], seg["unsafe"], seg["old_values"])
    t_b, w_b = head_targets(*args, 4)
    f = [a.astype(np.float32) for a in args[1:4]]
    t_f, w_f = head_targets(args[0], *f, args[4], 4)
    np.testing.assert_array_equal(np.asarray(t_b), np.asarray(t_f))
    np.testing.assert_array_equal(np.asarray(w_b), np.asarray(w_f))
    t1, w1 = head_targets(*(a[:, 2] for a in args), 4)  # a single env, [T]
    np.testing.assert_array_equal(np.asarray(t1), np.asarray(t_b)[:, 2])
    np.testing.assert_array_equal(np.asarray(w1), np.asarray(w_b)[:, 2])
    with pytest.raises(ValueError):
        head_targets(*args, 0)


@pytest.mark.parametrize("unsafe_reward", [-500.0, -5000.0, math.nan, math.inf])
def test_invariance_to_unsafe_reward(unsafe_reward):
    base = make_segment(3, unsafe_reward=0.0)
    other = dict(base, rewards=np.where(base["unsafe"], np.float32(unsafe_reward), base["rewards"]))

    def outs(s):
        ht = head_targets(s["rewards"], s["terminated"], s["truncated"], s["unsafe"], s["old_values"], 5)
        mg = masked_gae(
            s["rewards"],
            s["values"],
            s["next_values"],
            s["terminated"],
            s["done"],
            s["unsafe"],
            gamma=0.99,
            lam=0.95,
        )
        return [np.asarray(x) for x in (*ht, mg)]

    for a, b in zip(outs(base), outs(other), strict=True):
        assert np.all(np.isfinite(b))
        assert a.tobytes() == b.tobytes()
    # ... and the loss on those targets is the same too
    pred = np.random.default_rng(0).normal(size=outs(base)[0].shape)
    la = head_loss(pred, *outs(base)[:2])
    lb = head_loss(pred, *outs(other)[:2])
    assert float(la) == float(lb) and np.isfinite(float(la))


def value_from_heads(heads, gamma, n):
    """V(s) from the heads with the library's weights (the update forms it as one matrix-vector product)."""
    return np.sum(np.asarray(heads, np.float64) * np.asarray(head_discounts(gamma, n), np.float64), axis=-1)


def test_head_discounts_weigh_the_heads_as_eq_17():
    rng = np.random.default_rng(4)
    n, gamma = 4, 0.9
    heads = rng.normal(size=(3, 5, n + 1))
    ref = np.zeros((3, 5))
    for k in range(n + 1):
        ref += gamma**k * heads[..., k]
    np.testing.assert_allclose(value_from_heads(heads, gamma, n), ref, rtol=1e-5, atol=1e-5)


def test_value_from_heads_on_true_targets_is_the_n_step_return():
    # On a fully observed episode ending at a goal, the targets summed by value_from_heads give
    # sum_{k<n} gamma^k r_{t+k} + gamma^n V_old(s_{t+n}), i.e. the n-step return with V_old = 0 after the end.
    T, n, gamma = 12, 3, 0.9
    r = np.arange(1.0, T + 1)[:, None]
    v = (100.0 + np.arange(T))[:, None]
    term = np.zeros((T, 1), bool)
    term[8] = True
    tgt, _ = head_targets(r, term, np.zeros_like(term), np.zeros_like(term), v, n)
    got = np.asarray(value_from_heads(tgt, gamma, n))[:9, 0]
    ref = []
    for t in range(9):
        g = sum(gamma**k * r[t + k, 0] for k in range(n) if t + k <= 8)
        g += gamma**n * (v[t + n, 0] if t + n <= 8 else 0.0)
        ref.append(g)
    np.testing.assert_allclose(got, ref, rtol=1e-5)


def test_head_loss():
    rng = np.random.default_rng(5)
    pred, tgt = rng.normal(size=(4, 3, 6)), rng.normal(size=(4, 3, 6))
    w = (rng.random(size=(4, 3, 6)) < 0.6).astype(np.float32)
    ref = (w * (pred - tgt) ** 2).sum() / max(w.sum(), 1.0)
    np.testing.assert_allclose(float(head_loss(pred, tgt, w)), ref, rtol=1e-5)
    assert float(head_loss(pred, tgt, np.zeros_like(w))) == 0.0
    grad = jax.grad(head_loss)(jnp.asarray(pred, jnp.float32), tgt, w)
    np.testing.assert_allclose(np.asarray(grad), 2 * w * (pred - tgt) / max(w.sum(), 1.0), rtol=1e-4, atol=1e-6)
    assert np.all(np.asarray(grad)[w == 0] == 0)  # masked entries get no gradient


def test_jit_and_vmap_match_loop():
    segs = [make_segment(s, 20, 5, unsafe_reward=-9.0) for s in (16, 17, 18)]
    keys = ("rewards", "terminated", "truncated", "unsafe", "old_values")
    stack = [np.stack([s[k] for s in segs]) for k in keys]
    f = jax.jit(jax.vmap(functools.partial(head_targets, n=3)))
    tgt, w = f(*stack)
    for b, seg in enumerate(segs):
        ref_t, ref_w = ref_head_targets(seg, 3)
        np.testing.assert_array_equal(np.asarray(tgt[b]), ref_t)
        np.testing.assert_array_equal(np.asarray(w[b]), ref_w)
