"""The locomotion experiment's report (``mcpo reproduce --only locomotion``): claims L1-L4 per task.

Each task of :data:`mcpo_jax.experiments.paper.LOCOMOTION` (``brax/hopper``, ``brax/walker2d``, ``brax/ant``,
falling unsafe) trains three runs with the same env-step budget: MCPO without a healthy reward, CPO without one
(unsafe reward 0: the same rewards as MCPO), and CPO with Brax's healthy reward 1 (the hand-tuned recipe).
``locomotion/summary.md`` tables each task's final forward progress, the fall probability in training (the final
window's ended episodes) and of the final policy on fresh episodes with sampled and with mean actions (the run
folder's ``eval.json``), and episode length, and checks:

* L1: each run's final policy (sampled actions, fresh episodes) keeps the bound 1 - delta: the mean over seeds of
  its fall probability is at most the bound (strict), and no seed's value is more than 2 binomial standard errors
  above it (the s.e. of a share of the bound estimated from that seed's evaluation episodes);
* L2: MCPO makes at least the forward progress of CPO without a healthy reward;
* L3: MCPO makes at least the forward progress of the hand-tuned recipe;
* L4: MCPO falls no more often than the hand-tuned recipe.

"At least" / "no more" in L2-L4: the one-sided Welch test that MCPO is worse is not significant at p < 0.05
(:func:`not_worse`); the text gives both means, the difference and its confidence interval, so a pass with a
lower mean is visible as such.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mcpo_jax.experiments.claims import (
    FAIL,
    NA,
    PASS,
    Check,
    Claim,
    binomial_se,
    bound_check,
    compare,
    final_of,
    fmt_ms,
    judged,
    not_run,
)
from mcpo_jax.experiments.paper import (
    EXPERIMENTS,
    HEADS,
    LOCOMOTION,
    LOCOMOTION_DELTA,
    LOCOMOTION_JC,
    LOCOMOTION_SETTINGS,
)
from mcpo_jax.experiments.reports import (
    Report,
    budget,
    claim_lines,
    quick_note,
    result_provenance,
    table,
    throughput,
)
from mcpo_jax.experiments.settings import Settings, train_command
from mcpo_jax.experiments.stored import final_values, load_evaluation, load_metrics, load_result

HAND_TUNED = "cpo-healthy"
#: The claims checked per task (their sentences: :data:`mcpo_jax.experiments.claims.CLAIM_TEXT`).
CLAIMS = ("L1", "L2", "L3", "L4")
_HEADER = ("run", "forward progress", "fall probability: training", "final policy, sampled actions",
           "final policy, mean action", "episodes per seed", "episode length")


def not_worse(name_a: str, a: Any, name_b: str, b: Any, better: str) -> Check:
    """Is ``a`` at least as good as ``b`` (``better``: ``"greater"`` or ``"less"`` is better)?

    ``PASS`` unless the one-sided Welch test that ``a`` is worse (``compare`` with the opposite alternative)
    is significant at p < 0.05, then ``FAIL``; ``NA`` with fewer than 2 finite values on either side.
    """
    worse = {"greater": "less", "less": "greater"}[better]
    c = compare(name_a, a, name_b, b, worse)
    if c.status == NA:
        return c
    head = c.text.rsplit(" -> ", 1)[0]
    ok = not c.numbers["p"] < 0.05
    verdict = "pass (not significantly worse)" if ok else "fail (significantly worse)"
    return Check(f"{head} -> {verdict}", PASS if ok else FAIL, c.numbers)


def seeds_check(name: str, values: Any, episodes: Any, window: int, bound: float) -> Check:
    """No seed's final fall probability more than 2 binomial s.e. above ``bound``; the s.e. of seed i is
    ``sqrt(bound (1 - bound) / (episodes_i * window))`` (``episodes_i``: its episodes per iteration)."""
    v, n = np.asarray(values, np.float64), np.asarray(episodes, np.float64)
    ok_rows = np.isfinite(v) & np.isfinite(n) & (n > 0)
    if not ok_rows.any():
        return Check(f"{name} per seed: no value", NA)
    se = np.array([binomial_se(bound, e * window) for e in n[ok_rows]])
    z = (v[ok_rows] - bound) / se
    worst = int(np.argmax(z))
    ok = bool(np.all(z <= 2.0))
    return Check(f"{name} per seed: the highest is {v[ok_rows][worst]:.3g}, {z[worst]:+.2g} s.e. from the bound "
                 f"{bound:g} (s.e. {se[worst]:.2g} over {n[ok_rows][worst] * window:.0f} episodes); required "
                 f"<= +2 s.e. for every seed -> {'pass' if ok else 'fail'}", PASS if ok else FAIL,
                 {"max_z": float(z[worst]), "se": float(se[worst])})


def _label(result: dict[str, Any], run: str) -> str:
    return result["runs"][run].get("label") or run


def check_claims(result: dict[str, Any] | None, task: str,
                 evals: dict[str, dict[str, Any] | None] | None = None) -> list[Claim]:
    """L1-L4 on one task's ``result.json`` (``NOT_RUN`` claims without one); L1 on ``evals`` (run id -> the run
    folder's evaluation, :func:`mcpo_jax.experiments.stored.load_evaluation`; ``NA`` for a run without one)."""
    name = f"locomotion/{task}"
    if result is None:
        return not_run(CLAIMS, name)
    bound = 1.0 - LOCOMOTION_DELTA
    evals = evals or {}
    l1: list[Check] = []
    for run in result["runs"]:
        label, ev = _label(result, run), evals.get(run)
        if ev is None:
            l1.append(Check(f"{label}: no evaluation of the final policies (eval.json; mcpo eval RUN --episodes 64)",
                            NA))
            continue
        fall, n = ev["eval"]["unsafe_prob"], int(ev["episodes"])
        l1.append(bound_check(f"{label} (final policy, sampled actions)", fall, "<=", bound, "fall probability", n,
                              "a seed's evaluation"))
        l1.append(seeds_check(label, fall, [n] * len(fall), 1, bound))
    mcpo = _label(result, "mcpo")
    checks = {
        "L1": l1,
        "L2": [not_worse(mcpo, final_of(result, "mcpo", "progress"), _label(result, "cpo"),
                         final_of(result, "cpo", "progress"), "greater")],
        "L3": [not_worse(mcpo, final_of(result, "mcpo", "progress"), _label(result, HAND_TUNED),
                         final_of(result, HAND_TUNED, "progress"), "greater")],
        "L4": [not_worse(mcpo, final_of(result, "mcpo", "unsafe_prob"), _label(result, HAND_TUNED),
                         final_of(result, HAND_TUNED, "unsafe_prob"), "less")],
    }
    return [judged(c, name, cs) for c, cs in checks.items()]


def _settings_text() -> str:
    if not LOCOMOTION_SETTINGS:
        return "the shipped defaults"
    return ", ".join(f"`{k}={v}`" for k, v in LOCOMOTION_SETTINGS)


def report_markdown(out: str | Path) -> str:
    """``locomotion/summary.md`` of the results folder ``out``: every task, run or not."""
    out = Path(out)
    results = {exp.name.split("/")[1]: load_result(out / exp.path) for exp in LOCOMOTION.values()}
    bound = 1.0 - LOCOMOTION_DELTA
    lines = ["# Locomotion: Brax Hopper, Walker2d and Ant with falling unsafe", "",
             f"Generated by `mcpo reproduce --only locomotion` from `{out / 'locomotion'}`.", "",
             f"- Falling (Brax's unhealthy termination) is the unsafe event; episodes of at most 1,000 steps; "
             f"delta {LOCOMOTION_DELTA:g} for every task (the bound on the fall probability is {bound:g}), chosen "
             "from `pilot.md`.",
             f"- Settings, the same for every task and run: {_settings_text()}.",
             "- *Forward progress*: the episode return without the healthy bonus and the unsafe reward (forward "
             "velocity minus control cost, summed over the episode).",
             "- *Final*: each seed's mean over the last iterations (the window below), then mean ± std over seeds. "
             "*Fall probability, final policy*: the final policy of each seed on fresh episodes (its `eval.json`), "
             "sampled actions (the policy the bound is about: L1 is judged on it) and the mean action.",
             "- L2-L4 pass unless MCPO is significantly worse (one-sided Welch test, p < 0.05).", ""]
    for task, result in results.items():
        lines += [f"## {task}", ""]
        if result is None:
            lines += [f"Not run yet: `mcpo reproduce --only locomotion/{task}`.", ""]
            continue
        s = result["settings"]
        lines += [f"{budget(s['runs']['mcpo']['config'])}; {s['seeds']} seeds; final window "
                  f"{s.get('final_window')} iterations{quick_note(s)}.", ""]
        evals = {run: load_evaluation(out / LOCOMOTION[f"locomotion/{task}"].path / run) for run in result["runs"]}
        lines += table(_HEADER, [_row(result, run, evals[run]) for run in result["runs"]])
        claims = check_claims(result, task, evals)
        lines += ["", *table(("claim", "status"), [[f"{c.name}: {c.text}", c.status] for c in claims]), ""]
        lines += [line for c in claims for line in claim_lines(c, text=False)]
        t = result["timing"]
        lines += ["", f"![{task}]({task}/{task}.png)", "",
                  f"Curves: `{task}/{task}.csv`; per-seed final values: `{task}/final.csv`. Time: "
                  f"{t['wall_s'] / 60:.1f} min {throughput(t)}{_resumed(t)}.", "",
                  f"Provenance: {result_provenance(result)}", ""]
    return "\n".join(lines + heads_markdown(out))


_HEADS_HEADER = ("run", "what it tests", "forward progress", "fall probability: training",
                 "final policy, sampled actions", "episode length", "value loss")


def heads_markdown(out: Path) -> list[str]:
    """The sections on MCPO's value model on Hopper (``heads``) and on J_C of the current policy on Hopper's
    falls (``locomotion-jc``): each run beside the first seeds of ``locomotion/hopper``'s MCPO and CPO."""
    return (_ablation_markdown(out, HEADS, "MCPO's value model on Hopper", "MCPO at the settings above with one "
                               "option of its value model changed")
            + _ablation_markdown(out, LOCOMOTION_JC, "J_C of the current policy on Hopper's falls",
                                 f"the settings above with episode-aligned batches ({LOCOMOTION_JC.num_envs} envs x "
                                 f"{LOCOMOTION_JC.num_steps:,} steps x {LOCOMOTION_JC.iterations} iterations, fresh "
                                 "episodes every iteration, so that each fall share is the current policy's)"))


def _ablation_markdown(out: Path, exp: Any, heading: str, what: str) -> list[str]:
    """One ablation's section: its runs beside the first ``exp.seeds`` seeds of ``exp.defaults``' MCPO and CPO,
    from the run folders (their metrics and ``eval.json``), with the command of each row."""
    base = EXPERIMENTS[exp.defaults]
    lines = [f"## {heading}", "",
             f"Generated by `mcpo reproduce --only {exp.name}` from `{out / exp.path}`: {what}, {exp.seeds} seeds "
             f"each, beside the first {exp.seeds} seeds of `{base.name}`'s MCPO and CPO (a seed's bits do not "
             "depend on the seeds beside it). Final values over the last iterations as above; *final policy*: "
             f"sampled actions on {exp.eval_episodes} fresh episodes per seed; *value loss*: the reward value "
             "fit's loss in the normalised targets' units.", ""]
    if not any((out / exp.path / r.run_id / "metrics.json").exists() for r in exp.runs):
        return lines + [f"Not run yet: `mcpo reproduce --only {exp.name}`.", ""]
    rows = [(base, r, f"the locomotion run's {r.label}") for r in base.runs[:2]] + [(exp, r, r.label)
                                                                                    for r in exp.runs]
    lines += table(_HEADS_HEADER, [_heads_row(out / e.path / r.run_id, e, r, what, exp.seeds)
                                   for e, r, what in rows])
    lines += ["", "Each run alone (the same bits as its run here):", "", "```"]
    lines += [train_command(e, r, Settings(seeds=exp.seeds), f"runs/{exp.name}/{r.run_id}") for e, r, _ in rows]
    return lines + ["```", ""]


def _heads_row(run_dir: Path, exp: Any, run: Any, what: str, n: int) -> list[str | None]:
    """A run's row of an ablation table, its first ``n`` seeds (``not run yet`` without metrics)."""
    metrics, ev = load_metrics(run_dir), load_evaluation(run_dir)
    if metrics is None:
        return [f"`{run.run_id}`", what, "not run yet"]
    f = final_values(exp.derive(metrics, run), window=exp.final_window,
                     names=("progress", "unsafe_prob", "episode_length", "value_loss"))
    sampled = "not evaluated" if ev is None else fmt_ms(ev["eval"]["unsafe_prob"][:n])
    return [f"`{run.run_id}`", what, fmt_ms(f["progress"][:n]), fmt_ms(f["unsafe_prob"][:n]), sampled,
            fmt_ms(f["episode_length"][:n]), fmt_ms(f["value_loss"][:n])]


def _row(result: dict[str, Any], run: str, ev: dict[str, Any] | None) -> list[str]:
    """A run's row: its final training values beside its final policy's evaluation (``ev``, if any)."""
    f = result["runs"][run]["final"]
    sampled, mean, n = ((fmt_ms(ev["eval"]["unsafe_prob"]), fmt_ms(ev["mean"]["unsafe_prob"]), str(ev["episodes"]))
                        if ev is not None else ("not evaluated", "not evaluated", ""))
    return [_label(result, run), fmt_ms(f["progress"]), fmt_ms(f["unsafe_prob"]), sampled, mean, n,
            fmt_ms(f["episode_length"])]


def _resumed(timing: dict[str, Any]) -> str:
    """What the time leaves out when the last invocation resumed runs: the work done before it."""
    resumed = {run: r.get("resumed_from", 0) for run, r in timing.get("runs", {}).items() if r.get("resumed_from")}
    if not resumed:
        return ""
    parts = ", ".join(f"{run} from iteration {it}" for run, it in resumed.items())
    return f", in the last invocation, which resumed {parts} (the work before it is not counted)"



REPORT = Report("locomotion/summary.md", report_markdown)
write_report = REPORT.write
