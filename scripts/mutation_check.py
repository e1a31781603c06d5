"""Mutation check: plant semantic bugs in a copy of the project and show that the fast test suite catches each.

    python scripts/mutation_check.py                 # every mutation; prints the table
    python scripts/mutation_check.py --only c_per_length,gae_discount
    python scripts/mutation_check.py --list          # the mutations, not run
    python scripts/mutation_check.py --out mutation.md  # also write the table (Markdown) to a file

Each mutation replaces one exact snippet of one source file (the snippet must occur exactly once, so a
mutation whose code has moved fails loudly instead of testing nothing). The project's tracked and untracked
(not ignored) files are copied to a temporary folder once; for each mutation the file is patched there, the
fast suite is run (``pytest -x -m 'not slow'``: the mutation's hint tests first, then, if those pass, the
whole fast suite), and the file is restored. A mutation is *caught* when a test fails. Before the
mutations the hint tests are run once unmutated, so that a failure is the mutation's and not a test that
already fails. ``PYTHONPATH`` points at the copy, so the copy's packages are the ones imported, also by the
subprocesses the tests start.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mcpo_jax.report import markdown

ROOT = Path(__file__).resolve().parent.parent


@dataclasses.dataclass(frozen=True)
class Mutation:
    name: str
    file: str
    old: str
    new: str
    hint: tuple[str, ...]  # test files run first (the whole fast suite follows if they pass)
    what: str


M = Mutation
MUTATIONS: tuple[Mutation, ...] = (
    M("reward_adv_sign", "mcpo_jax/algo/update.py",
      "adv = jnp.where(w > 0, (est.adv - a_mean) / (a_std + 1e-8), 0.0)",
      "adv = jnp.where(w > 0, -(est.adv - a_mean) / (a_std + 1e-8), 0.0)",
      ("tests/algo/test_learning_smoke.py",), "reward advantage's sign flipped in the policy step"),
    M("cost_adv_sign", "mcpo_jax/algo/update.py",
      "static.dist.log_prob(dist_k, est.action), adv, est.cost_adv)",
      "static.dist.log_prob(dist_k, est.action), adv, -est.cost_adv)",
      ("tests/algo/test_step_direction.py",), "cost advantage negated in the policy step"),
    M("c_per_length", "mcpo_jax/algo/constraint.py",
      "c = (cost_est - bound) / jnp.maximum(length_est, 1.0) if per_sample else cost_est - bound",
      "c = (cost_est - bound) if per_sample else cost_est - bound",
      ("tests/algo/test_step_direction.py",), "c not divided by the mean episode length"),
    M("c_bound_term", "mcpo_jax/algo/constraint.py",
      "    m = episode_metrics(stats)\n    bound = 1.0 - delta if cost_limit is None else cost_limit",
      "    m = episode_metrics(stats)\n    bound = delta if cost_limit is None else cost_limit",
      ("tests/algo/test_step_direction.py",), "c against delta instead of the bound 1 - delta"),
    M("output_norm_bias", "mcpo_jax/algo/networks.py",
      'bias = (norm.sigma * out["bias"] + norm.mu - mu) / sigma',
      'bias = (norm.sigma * out["bias"] + norm.mu + mu) / sigma',
      ("tests/algo/test_reported_metrics.py",), "output normalisation's bias - mu made + mu"),
    M("safe_return_denominator", "mcpo_jax/algo/rollout.py",
      '"safe_return": mean(stats.ret, safe_w, n_safe),',
      '"safe_return": mean(stats.ret, safe_w, n),',
      ("tests/algo/test_reported_metrics.py",), "safe_return divided by all ended episodes"),
    M("evaluate_after_end", "mcpo_jax/algo/evaluate.py",
      "ret = ret + jnp.where(alive, reward, 0.0)",
      "ret = ret + reward",
      ("tests/algo/test_reported_metrics.py",), "evaluate adds reward after an episode has ended"),
    M("gridworld_up_down", "envs_jax/gridworld.py",
      "_MOVES = ((0, 1), (0, -1), (-1, 0), (1, 0))",
      "_MOVES = ((0, -1), (0, 1), (-1, 0), (1, 0))",
      ("tests/envs/test_gridworld_reference.py",), "UP and DOWN swapped in the gridworld"),
    M("gae_lambda_validation", "mcpo_jax/config.py",
      '        _check_range("gae_lambda", self.gae_lambda, 0.0, 1.0)\n',
      "",
      ("tests/algo/test_validation.py",), "gae_lambda validation deleted"),
    M("cg_damping_validation", "mcpo_jax/config.py",
      '        _check_range("cg_damping", self.cg_damping, 0.0, math.inf, hi_open=True)\n',
      "",
      ("tests/algo/test_validation.py",), "cg_damping validation deleted"),
    M("gae_discount", "mcpo_jax/algo/advantages.py",
      "    deltas = _td_residuals(rewards, values, next_values, terminated, gamma)\n"
      "    return _discounted_reverse_sum(deltas, as_mask(done), gamma * lam)",
      "    deltas = _td_residuals(rewards, values, next_values, terminated, gamma)\n"
      "    return _discounted_reverse_sum(deltas, as_mask(done), lam)",
      ("tests/algo/test_advantages.py",), "GAE's discount gamma * lambda made lambda"),
    M("masked_gae_mask", "mcpo_jax/algo/advantages.py",
      "    deltas = jnp.where(as_mask(unsafe), jnp.zeros((), deltas.dtype), deltas)\n",
      "",
      ("tests/algo/test_advantages.py",), "masked GAE keeps the unsafe transition's residual"),
    M("head_discount_index", "mcpo_jax/algo/reward_heads.py",
      "return jnp.power(jnp.asarray(gamma, dtype), jnp.arange(n + 1, dtype=dtype))",
      "return jnp.power(jnp.asarray(gamma, dtype), jnp.arange(1, n + 2, dtype=dtype))",
      ("tests/algo/test_reward_heads.py",), "reward heads' discounts shifted by one head"),
    M("dual_sign", "mcpo_jax/algo/trust_region.py",
      "x_a = (hinv_g - (r / s_safe) * hinv_b) / jnp.maximum(lam_a, eps) - (c / s_safe) * hinv_b",
      "x_a = (hinv_g + (r / s_safe) * hinv_b) / jnp.maximum(lam_a, eps) - (c / s_safe) * hinv_b",
      ("tests/algo/test_trust_region.py",), "the dual step's nu term with the wrong sign (Eq. 11)"),
    M("recovery_sign", "mcpo_jax/algo/trust_region.py",
      "x_rec = -nu_rec * hinv_b",
      "x_rec = nu_rec * hinv_b",
      ("tests/algo/test_trust_region.py",), "the recovery step climbs the cost (Eq. 12)"),
    M("trust_region_radius", "mcpo_jax/algo/trust_region.py",
      "two_kappa = jnp.maximum(2.0 * kappa, eps)",
      "two_kappa = jnp.maximum(kappa, eps)",
      ("tests/algo/test_trust_region.py",), "the trust region's 2 kappa made kappa"),
    M("line_search_kl", "mcpo_jax/algo/trust_region.py",
      "return finite & (kl <= kappa) & ok_surr & (cost - cost_k <= jnp.maximum(-c, 0.0))",
      "return finite & ok_surr & (cost - cost_k <= jnp.maximum(-c, 0.0))",
      ("tests/algo/test_trust_region.py",), "line search accepts steps outside the KL ball"),
    M("line_search_improve", "mcpo_jax/algo/trust_region.py",
      "ok_surr = jnp.where(need_improve, surr - surr_k >= 0, True)",
      "ok_surr = True",
      ("tests/algo/test_trust_region.py",), "line search accepts a worse surrogate in the feasible cases"),
    M("fisher_damping", "mcpo_jax/algo/trust_region.py",
      "return vjp_fn(m_u)[0] + damping * v",
      "return vjp_fn(m_u)[0]",
      ("tests/algo/test_trust_region.py",), "the Fisher-vector product drops its damping"),
    M("truncation_bootstrap", "mcpo_jax/algo/ops/next_values.py",
      '    out = out.at[slot].set(vals, mode="drop")\n',
      "",
      ("tests/algo/test_next_values.py",), "a time-limit end bootstraps from the next episode's first state"),
    M("cpo_value_target", "mcpo_jax/algo/estimators.py",
      "return (adv + v)[..., None], jnp.ones_like(batch.reward)[..., None]",
      "return adv[..., None], jnp.ones_like(batch.reward)[..., None]",
      ("tests/algo/test_cost_options.py",), "CPO's value target is the advantage, not the return estimate"),
    M("heads_unsafe_reward", "mcpo_jax/algo/reward_heads.py",
      "valid_read = running & ~unsafe_here",
      "valid_read = running",
      ("tests/algo/test_reward_heads.py",), "the unsafe transition's reward enters the reward heads (Eq. 16)"),
    M("checkpoint_leaf_order", "mcpo_jax/runner/checkpoint.py",
      "    names = leaf_names(template)\n",
      "    names = sorted(leaf_names(template))\n",
      ("tests/run/test_checkpoint.py",), "checkpoint restore pairs arrays with leaves in name order"),
    M("resume_fresh_state", "mcpo_jax/runner/loop.py",
      'state, done = devices_lib.put(rows.lay, restored["state"]), int(meta["done"])',
      'state, done = rows.init(), int(meta["done"])',
      ("tests/run/test_bits.py",), "a resumed run restarts from a fresh state instead of the checkpoint"),
    M("kl_direction", "mcpo_jax/algo/update.py",
      "return jnp.stack([ratio * a, ratio * ca, static.dist.kl(d_k, d)], axis=-1)",
      "return jnp.stack([ratio * a, ratio * ca, static.dist.kl(d, d_k)], axis=-1)",
      ("tests/algo/test_update.py",), "the line search's KL(pi_k || pi) reversed"),
    M("cost_gamma_ignored", "mcpo_jax/algo/estimators.py",
      "discount = (lambda hp: hp.gamma) if config.cost_gamma is None else (lambda hp: hp.cost_gamma)",
      "discount = lambda hp: hp.gamma",
      ("tests/algo/test_cost_options.py",), "cost_gamma set but the cost GAE keeps the reward's gamma"),
    M("cost_window_order", "mcpo_jax/algo/constraint.py",
      "window = jnp.concatenate([window[1:], sums[None]])",
      "window = jnp.concatenate([window[:-1], sums[None]])",
      ("tests/algo/test_cost_options.py",), "the cost window drops its newest batch instead of its oldest"),
)


def _project_files(root: Path) -> list[str]:
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=root, check=True,
                         capture_output=True).stdout.decode()
    return [f for f in out.split("\0") if f and (root / f).is_file()]


def _copy(root: Path, dest: Path) -> None:
    for f in _project_files(root):
        (dest / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / f, dest / f)


def _pytest(copy: Path, args: list[str], timeout: float) -> tuple[bool, str]:
    """(passed, last line of pytest's output)."""
    env = dict(os.environ, PYTHONPATH=str(copy) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-m", "not slow", *args]
    try:
        p = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"timed out after {timeout:.0f} s (counted as caught only if a test failed: it did not)"
    lines = [ln for ln in p.stdout.splitlines() if ln.strip()]
    summary = lines[-1] if lines else p.stderr.strip().splitlines()[-1:]
    failed = [ln.split(" ", 1)[1] for ln in lines if ln.startswith(("FAILED ", "ERROR "))]
    return p.returncode == 0, (failed[0] if failed else str(summary))


def _check_imports_resolve_to(copy: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(copy))
    got = subprocess.run([sys.executable, "-c", "import mcpo_jax, envs_jax; print(mcpo_jax.__file__); "
                          "print(envs_jax.__file__)"], cwd=copy, env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    if not all(Path(p).resolve().is_relative_to(copy.resolve()) for p in got):
        raise SystemExit(f"the copy's packages are not the ones imported: {got}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default=None, metavar="NAME[,NAME]", help="run only these mutations")
    ap.add_argument("--list", action="store_true", help="list the mutations and exit")
    ap.add_argument("--out", default=None, metavar="FILE", help="also write the Markdown table here")
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds per pytest run (default 1200)")
    ap.add_argument("--workers", default="2", help="pytest-xdist workers for the whole-suite stage (default 2)")
    args = ap.parse_args(argv)
    chosen = list(MUTATIONS)
    if args.only:
        names = args.only.split(",")
        unknown = sorted(set(names) - {m.name for m in MUTATIONS})
        if unknown:
            ap.error(f"--only: unknown mutation(s) {', '.join(unknown)}; known: {', '.join(m.name for m in MUTATIONS)}")
        chosen = [m for m in MUTATIONS if m.name in names]
    if args.list:
        for m in chosen:
            print(f"{m.name:24s} {m.file:28s} {m.what}")
        return 0
    # Every snippet must be in the source exactly once before anything runs.
    for m in chosen:
        n = (ROOT / m.file).read_text().count(m.old)
        if n != 1:
            raise SystemExit(f"mutation {m.name}: its snippet occurs {n} times in {m.file} (must be once)")

    rows = []
    with tempfile.TemporaryDirectory(prefix="mcpo-mutation-") as tmp:
        copy = Path(tmp) / "project"
        _copy(ROOT, copy)
        _check_imports_resolve_to(copy)
        hints = sorted({h for m in chosen for h in m.hint})
        print(f"baseline: {len(hints)} hint test files, unmutated ...", flush=True)
        ok, line = _pytest(copy, ["-n", "0", *hints], args.timeout)
        if not ok:
            raise SystemExit(f"the unmutated hint tests fail ({line}); fix them first")
        for m in chosen:
            path = copy / m.file
            original = path.read_text()
            path.write_text(original.replace(m.old, m.new, 1))
            t0 = time.time()
            try:
                passed, line = _pytest(copy, ["-n", "0", *m.hint], args.timeout)
                stage = "hint tests"
                if passed:
                    passed, line = _pytest(copy, ["-n", args.workers, "--dist", "loadfile"], args.timeout)
                    stage = "fast suite"
            finally:
                path.write_text(original)
            rows.append((m, not passed, stage, line, time.time() - t0))
            print(f"{m.name}: {'caught' if not passed else 'MISSED'} ({stage}, {time.time() - t0:.0f} s) {line}",
                  flush=True)

    cells = [(f"`{m.name}`", f"`{m.file}`", m.what, "caught" if caught else "**missed**",
              f"`{line.split(' - ')[0]}` ({stage})" if caught else "-", f"{secs:.0f}")
             for m, caught, stage, line, secs in rows]
    table = markdown.table(("mutation", "file", "planted bug", "result", "first failing test (stage)", "s"), cells)
    n_caught = sum(r[1] for r in rows)
    table.append(f"\n{n_caught} of {len(rows)} mutations caught.")
    text = "\n".join(table)
    print("\n" + text)
    if args.out:  # atomically: a temporary file in the same folder, then a rename
        out = Path(args.out)
        tmp_out = out.with_name(f".{out.name}.tmp")
        tmp_out.write_text(text + "\n")
        os.replace(tmp_out, out)
    return 0 if n_caught == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
