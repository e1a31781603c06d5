"""The velocity benchmark's report (``mcpo reproduce --only velocity``): CPO beside OmniSafe's published table.

Each task of :data:`mcpo_jax.experiments.paper.VELOCITY` is CPO with ``cost_limit`` 25 on Safety-Gymnasium's
velocity task on Brax (``brax/<task>-velocity``), 10M env steps per seed, at the setting chosen for its 1,000-step
episodes (:data:`mcpo_jax.experiments.paper.VELOCITY_SETTINGS`). ``velocity/summary.md`` has, per task,
the final reward (mean ± std over seeds of each seed's mean over the last ``final_window`` iterations) beside
OmniSafe's published CPO row, and the episode cost by OmniSafe's two conventions and ours: the training cost as the
mean of each seed's last 100 ended episodes (OmniSafe's ``EpCost``, to set beside its curves), the final policy's
mean action on fresh episodes (its ``Evaluator``, to set beside its table) and the final policy's sampled actions
on fresh episodes (the policy the constraint is about), each from the run folder's ``eval.json``
(:func:`mcpo_jax.experiments.stored.load_evaluation`); then the claims, the learning curves and the wall-clock:

* V1: the evaluated sampled-action episode cost is at most the limit on the mean over seeds, and no seed is more
  than 2 standard errors of its own episodes above it;
* V2: the final reward is within OmniSafe's published mean ± 2 std (a comparison across simulators: Brax's
  spring pipeline against MuJoCo, not a proof).

Its next section is the same table at the library's defaults (``mcpo reproduce --only velocity-steps``,
:data:`mcpo_jax.experiments.paper.VELOCITY_STEPS`: 256 envs x 100 steps), then the ablation of whose episodes J_C
measures (``mcpo reproduce --only velocity-jc``,
:data:`mcpo_jax.experiments.paper.VELOCITY_JC`): per task, each run beside the defaults with the same columns and
its throughput.

Its last section measures why CPO rides above its limit on Hopper (``mcpo reproduce --only velocity-lag``): the
runs of :data:`mcpo_jax.experiments.paper.VELOCITY_LAG` beside ``velocity-steps/hopper``'s own, each with the episode
cost over the last ``LATE_WINDOW`` iterations, the share of those iterations above the limit and the J_C that the
steps used, and the ``mcpo train`` command that reruns it alone.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from mcpo_jax.experiments.claims import FAIL, NA, PASS, Check, Claim, compare, finite, fmt_ms, fmt_p, judged, not_run
from mcpo_jax.experiments.paper import (
    EXPERIMENTS,
    OMNISAFE_CPO,
    VELOCITY,
    VELOCITY_JC,
    VELOCITY_LAG,
    VELOCITY_LIMIT,
    VELOCITY_STEPS,
)
from mcpo_jax.experiments.reports import Report, claim_lines, quick_note, result_provenance, steps_per_s, table
from mcpo_jax.experiments.settings import Settings, train_command
from mcpo_jax.experiments.stored import final_values, load_evaluation, load_metrics, load_result

#: The claims checked per task (their sentences: :data:`mcpo_jax.experiments.claims.CLAIM_TEXT`).
CLAIMS = ("V1", "V2")
_COSTS = ("cost: training (last 100 episodes)", "cost: mean action", "cost: sampled")
_HEADER = ("task", "seeds", "reward", "OmniSafe reward", *_COSTS, "OmniSafe cost", "V1", "V2", "wall-clock")
_JC_HEADER = ("run", "what it tests", "reward", *_COSTS, "return (sampled)", "env steps/s")


def cost_check(costs: Any, ses: Any | None = None, limit: float = VELOCITY_LIMIT) -> Check:
    """V1 on the evaluated per-seed costs: ``mean(costs) <= limit`` (with the gap in standard errors over seeds)
    and, with ``ses`` (each seed's standard error over its own episodes), no seed above ``limit + 2 se``."""
    x = finite(costs)
    if x.size < 2:
        return Check("episode cost: fewer than 2 seeds with a value -> n/a", NA)
    mean, se = float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size))
    gap = (mean - limit) / se if se > 0 else math.copysign(math.inf, mean - limit)
    ok = mean <= limit
    where = "below" if mean <= limit else "above"
    text = (f"mean evaluated episode cost {mean:.4g} (± s.e. {se:.3g} over {x.size} seeds) "
            f"{'<=' if ok else '>'} {limit:g}: {abs(gap):.2g} s.e. {where} the limit")
    numbers = {"mean": mean, "bound": limit, "se": se, "gap_se": gap}
    if ses is not None:
        c, e = np.asarray(costs, np.float64), np.asarray(ses, np.float64)
        z = np.where(e > 0, (c - limit) / np.where(e > 0, e, 1.0), np.where(c > limit, np.inf, -np.inf))
        worst = int(np.nanargmax(z))
        high = [int(i) for i in np.flatnonzero(z > 2.0)]
        ok = ok and not high
        text += (f"; highest seed {worst}: {c[worst]:.4g} ± {e[worst]:.3g} ({z[worst]:+.2g} s.e. of its episodes)"
                 + (f", seeds {', '.join(map(str, high))} more than 2 s.e. above" if high else ""))
        numbers.update(worst_seed=worst, worst_z=float(z[worst]))
    return Check(text + f" -> {'pass' if ok else 'fail'}", PASS if ok else FAIL, numbers)


def last_episodes_cost(metrics: dict[str, Any], episodes: int = 100) -> list[float]:
    """Per seed, the mean cost of the last ``episodes`` ended episodes (OmniSafe's ``EpCost``: a window of 100
    over the episodes, not the iterations), from the iterations' ``episode_cost`` and ``num_episodes``: whole
    iterations from the last back, and the oldest one needed at the weight that makes ``episodes`` (its
    episodes' order is not recorded, so their mean stands for them); NaN for a seed with fewer episodes."""
    cost = np.asarray(metrics["episode_cost"], np.float64)
    count = np.asarray(metrics["num_episodes"], np.float64)
    out = []
    for c, n in zip(cost, count, strict=True):
        total = taken = 0.0
        for ci, ni in zip(c[::-1], n[::-1], strict=True):
            if ni <= 0 or not math.isfinite(ci):
                continue
            w = min(ni, episodes - taken)
            total, taken = total + w * ci, taken + w
            if taken >= episodes:
                break
        out.append(total / taken if taken >= episodes else math.nan)
    return out


def reward_check(rewards: Any, task: str) -> Check:
    """V2: ``mean(rewards)`` within OmniSafe's mean ± 2 std for ``task`` (n/a without a published row)."""
    x = finite(rewards)
    if task not in OMNISAFE_CPO or x.size == 0:
        return Check(f"no OmniSafe row for {task} -> n/a", NA)
    ref, ref_std = OMNISAFE_CPO[task][:2]
    lo, hi = ref - 2 * ref_std, ref + 2 * ref_std
    mean = float(x.mean())
    ok = lo <= mean <= hi
    return Check(f"mean final reward {mean:.5g} vs OmniSafe {ref:g} ± 2 x {ref_std:g} = [{lo:.5g}, {hi:.5g}] -> "
                 f"{'pass' if ok else 'fail'} ({(mean - ref) / ref:+.0%} of OmniSafe's mean)", PASS if ok else FAIL,
                 {"mean": mean, "low": lo, "high": hi})


def task_claims(result: dict[str, Any] | None, task: str, ev: dict[str, Any] | None = None,
                group: str = "velocity") -> list[Claim]:
    """V1 (on the evaluation ``ev``: :func:`mcpo_jax.experiments.stored.load_evaluation`) and V2 of one task's
    ``result.json`` (``NOT_RUN`` without one) of the experiment ``<group>/<task>``."""
    name = f"{group}/{task}"
    if result is None:
        return not_run(CLAIMS, name)
    final = result["runs"]["cpo"]["final"]
    v1 = (cost_check(ev["eval"]["episode_cost"], ev["eval"]["episode_cost_se"]) if ev is not None else
          Check("no evaluation of the final policies (eval.json): mcpo eval RUN --episodes 64 -> n/a", NA))
    checks = {"V1": [v1], "V2": [reward_check(final["return"], task)]}
    return [judged(c, name, cs) for c, cs in checks.items()]


def _cost_cells(metrics: dict[str, Any] | None, ev: dict[str, Any] | None, seeds: int | None = None) -> list[str]:
    """The three episode-cost cells of a run: training (last 100 ended episodes), evaluated mean action, evaluated
    sampled actions (mean ± std over seeds, and the highest seed); the first ``seeds`` seeds only, if given."""
    train = "n/a" if metrics is None else fmt_ms(last_episodes_cost(metrics)[:seeds])
    if ev is None:
        return [train, "not evaluated", "not evaluated"]
    sampled = ev["eval"]["episode_cost"][:seeds]
    return [train, fmt_ms(ev["mean"]["episode_cost"][:seeds]), f"{fmt_ms(sampled)} (max {max(sampled):.3g})"]


def report_markdown(out: str | Path) -> str:
    """``velocity/summary.md`` of the results folder ``out``."""
    out = Path(out)
    lines = ["# The velocity benchmark: CPO on Safety-Gymnasium's velocity tasks (Brax)", "",
             f"Generated by `mcpo reproduce --only velocity` from `{out / 'velocity'}`. CPO with `cost_limit` "
             f"{VELOCITY_LIMIT:g} (at most {VELOCITY_LIMIT:g} steps over the speed threshold per 1,000-step episode); "
             "10M env steps per seed, at the setting chosen for these 1,000-step episodes (the J_C section below): "
             "every iteration 32 fresh episodes played whole by the current policy (`reset_each_iteration`, 32 envs "
             "x 1,000 steps), and the step aims J_C two standard errors of the batch's episodes up at the limit "
             "(`cost_confidence=2`). *Reward*: each seed's mean over the last iterations (the window below), then "
             "mean ± std over seeds. The episode cost by OmniSafe's two conventions and ours, mean ± std over seeds: "
             "*training* is each seed's last 100 ended episodes (OmniSafe's `EpCost`, as its training curves show "
             "it); *mean action* is the final policy's mean action on fresh episodes (OmniSafe's `Evaluator` with "
             "`deterministic=True`, which most likely made its table; it uses 10 episodes, we use the "
             "`eval.json` episodes per seed); *sampled* is the final policy as it was trained, sampled actions on "
             "fresh episodes: the policy the constraint is about, on which V1 is judged. OmniSafe's row is its "
             "published CPO result (MuJoCo, 1e7 env steps, its own seeds).", ""]
    lines += benchmark_lines(out, VELOCITY, "velocity")
    lines += ["## At the library's defaults: 256 envs x 100 steps", "",
              f"Generated by `mcpo reproduce --only velocity-steps` from `{out / 'velocity-steps'}`: the same tasks "
              "and budget with 256 envs x 100 steps per iteration and J_C the cost of the episodes that ended in the "
              "batch (each played by the last 10 policies); the columns as above.", ""]
    lines += benchmark_lines(out, VELOCITY_STEPS, "velocity-steps", figures="../velocity-steps/")
    return "\n".join(lines + jc_markdown(out) + lag_markdown(out))


def benchmark_lines(out: Path, experiments: dict[str, Any], group: str, figures: str = "") -> list[str]:
    """The benchmark table of one group's tasks (``experiments``: name -> Experiment), its claims, figures
    (``figures``: their folder relative to ``velocity/summary.md``) and provenance."""
    results = {exp.name.split("/")[1]: (exp, load_result(out / exp.path)) for exp in experiments.values()}
    runs = {task: out / exp.path / exp.runs[0].run_id for task, (exp, _) in results.items()}
    evals = {task: load_evaluation(d) for task, d in runs.items()}
    lines = table(_HEADER, [_task_row(task, r, runs[task], evals[task], group) for task, (_, r) in results.items()])
    lines += ["", f"### Claims ({group})" if figures else "## Claims", ""]
    lines += [line for task, (_, r) in results.items() for c in task_claims(r, task, evals[task], group)
              for line in claim_lines(c, task)]
    lines += ["", f"### Figures ({group})" if figures else "## Figures", ""]
    for task, (_, r) in results.items():
        if r is not None:
            lines += [f"![{task}]({figures}{task}/{task}.png)", ""]
    lines += [f"### Provenance ({group})" if figures else "## Provenance", ""]
    lines += [f"- {task}: {result_provenance(r)}" for task, (_, r) in results.items()]
    return lines + [""]


def _task_row(task: str, r: dict[str, Any] | None, run_dir: Path, ev: dict[str, Any] | None, group: str
              ) -> list[str | None]:
    """A task's row of the benchmark table, OmniSafe's published row beside ours (blank cells when not run)."""
    ref = OMNISAFE_CPO.get(task)
    ref_r = f"{ref[0]:g} ± {ref[1]:g}" if ref else "n/a"
    ref_c = f"{ref[2]:g} ± {ref[3]:g}" if ref else "n/a"
    if r is None:
        return [task, "not run", None, ref_r, None, None, None, ref_c]
    f = r["runs"]["cpo"]["final"]
    claims = task_claims(r, task, ev, group)
    return [task, str(r["settings"]["seeds"]), fmt_ms(f["return"]), ref_r, *_cost_cells(load_metrics(run_dir), ev),
            ref_c, claims[0].status, claims[1].status, f"{r['timing']['wall_s'] / 60:.1f} min"]


def jc_markdown(out: str | Path) -> list[str]:
    """The lines of the summary's section on whose episodes J_C measures (``velocity-jc``)."""
    out = Path(out)
    lines = ["## J_C of the current policy", "",
             "Whose episodes J_C measures: with 256 envs x 100 steps and 1,000-step episodes, the episodes that end "
             "in a batch were played by the last 10 policies (and on HalfCheetah, which never falls, all 256 end "
             "together every 10th iteration). Each run beside the defaults (`velocity-steps/<task>`'s run, its first "
             "seeds: a seed's bits do not depend on the seeds beside it), 10M env steps per seed. Columns as "
             "above; *return (sampled)* is the evaluated sampled-action return; *env steps/s* the run's training "
             "throughput here (2 host devices).", ""]
    for name, exp in VELOCITY_JC.items():
        task = name.split("/")[1]
        base = EXPERIMENTS[exp.defaults]
        result, base_result = load_result(out / exp.path), load_result(out / base.path)
        lines += [f"### {task}", ""]
        if not any((out / exp.path / r.run_id / "metrics.json").exists() for r in exp.runs):
            lines += [f"Not run yet: `mcpo reproduce --only {name}`.", ""]
            continue
        n = exp.seeds
        rows = [(base, base.runs[0], "the defaults", base_result)] + [(exp, r, r.label, result) for r in exp.runs]
        lines += table(_JC_HEADER, [_jc_row(out / e.path / r.run_id, e.final_window, n, what, res)
                                    for e, r, what, res in rows])
        lines += ["", "Each run alone (trained and evaluated; the defaults' stored run was evaluated afterwards by "
                  f"`mcpo eval RUN --episodes {exp.eval_episodes}`, the same keys):", "", "```"]
        for e, r, _, _ in rows:
            lines.append(train_command(e, r, Settings(seeds=n), f"runs/velocity-jc/{task}/{r.run_id}"))
        lines += ["```", "", f"Provenance: {result_provenance(result) if result else _run_provenance(out / exp.path)}",
                  ""]
    return lines


def _jc_row(run_dir: Path, window: int, seeds: int, what: str, result: dict[str, Any] | None) -> list[str | None]:
    """A run's row of the J_C tables, its first ``seeds`` seeds (``not run yet`` while it has no metrics)."""
    ev, metrics = load_evaluation(run_dir), load_metrics(run_dir)
    if metrics is None:  # not finished (a checkpoint, if any, resumes it)
        return [f"`{run_dir.name}`", what, "not run yet"]
    reward = fmt_ms(final_values(metrics, window=window, names=("return",))["return"][:seeds])
    ret = "n/a" if ev is None else fmt_ms(ev["eval"]["return"][:seeds])
    return [f"`{run_dir.name}`", what, reward, *_cost_cells(metrics, ev, seeds), ret, steps_per_s(result, run_dir.name)]


def _run_provenance(exp_dir: Path) -> str:
    """Before an experiment's ``result.json`` exists: where its finished runs came from (each run folder's
    ``config.json`` names no commit, so the experiment's result is what records it)."""
    return f"the finished run folders under `{exp_dir}`; the commit is recorded when the experiment's result is written"


#: Iterations of the lag table's late window: long enough to hold many ups and downs of the episode cost.
LATE_WINDOW = 100


def late_values(metrics: dict[str, Any], limit: float = VELOCITY_LIMIT, window: int = LATE_WINDOW
                ) -> dict[str, list[float]]:
    """Per seed, over those of the last ``window`` iterations in which an episode ended (``episode_cost``
    finite): the mean episode cost, the share of them with an episode cost above ``limit``, and the mean J_C
    that the steps used (``cost_estimate``). The final window of every report (:func:`stored.final_values`),
    skipping the iterations without an ended episode; a seed with none in its window is NaN."""
    cost = np.asarray(metrics["episode_cost"], np.float64)
    ended = np.isfinite(cost)
    late = {"episode_cost": cost, "above": np.where(ended, cost > limit, np.nan),
            "cost_estimate": np.where(ended, np.asarray(metrics["cost_estimate"], np.float64), np.nan)}
    return final_values(late, window, names=tuple(late))


def lag_markdown(out: str | Path) -> list[str]:
    """The lines of the summary's section on why CPO rides above its limit on Hopper."""
    out = Path(out)
    hopper = EXPERIMENTS[VELOCITY_LAG.defaults]
    lines = ["## Hopper: why CPO rides above its limit", "",
             f"Generated by `mcpo reproduce --only {VELOCITY_LAG.name}` from `{out / VELOCITY_LAG.path}`, beside "
             f"`{hopper.name}`'s run (the defaults).", ""]
    result, base = load_result(out / VELOCITY_LAG.path), load_result(out / hopper.path)
    rows = [(hopper, hopper.runs[0], f"the defaults (`{hopper.name}`'s run, its first {VELOCITY_LAG.seeds} seeds)",
             out / hopper.path / hopper.runs[0].run_id)]
    rows += [(VELOCITY_LAG, r, r.label, out / VELOCITY_LAG.path / r.run_id) for r in VELOCITY_LAG.runs]
    metrics = [load_metrics(d) for *_, d in rows]
    if result is None or base is None or any(m is None for m in metrics):
        return lines + [f"Not run yet: `mcpo reproduce --only {hopper.name}` and `--only {VELOCITY_LAG.name}`.", ""]
    s = result["settings"]
    n = s["seeds"]  # the defaults' first n seeds: the same seeds, and the same bits as a run of n seeds
    metrics[0] = {k: np.asarray(v)[:n] for k, v in metrics[0].items()}
    late = [late_values(m) for m in metrics]
    finals = [{k: v[:n] for k, v in base["runs"][hopper.runs[0].run_id]["final"].items()}]
    finals += [result["runs"][r.run_id]["final"] for r in VELOCITY_LAG.runs]
    lines += [f"*Final*: the last {s['final_window']} iterations of each seed, as above; *late*: those of the last "
              f"{LATE_WINDOW} iterations in which an episode ended. *Above {VELOCITY_LIMIT:g}*: the share of late "
              f"iterations whose episode cost is above the task's limit {VELOCITY_LIMIT:g}. *J_C used*: the estimate "
              "that the steps were taken with (the cost of the episodes that ended in the batch, or the life "
              f"table's). *p*: one-sided Welch test over seeds that the late episode cost is below the defaults'. "
              f"{s['seeds']} seeds each{quick_note(s)}.", ""]
    header = ("run", "what it tests", "final episode cost", "late episode cost", "p", f"above {VELOCITY_LIMIT:g}",
              "J_C used (late)", "final reward")
    lines += table(header, [_lag_row(r.run_id, what, lv, f, late[0] if r is not hopper.runs[0] else None)
                            for (_, r, what, _), lv, f in zip(rows, late, finals, strict=True)])
    lines += ["", "Each run alone (the same bits as its run here):", "", "```"]
    lines += [train_command(exp, r, Settings(seeds=VELOCITY_LAG.seeds), f"runs/velocity/{r.run_id}")
              for exp, r, *_ in rows]
    lines += ["```", "", f"![{VELOCITY_LAG.stem}](../{VELOCITY_LAG.path}/{VELOCITY_LAG.stem}.png)", "",
              f"Provenance: {result_provenance(result)}", ""]
    return lines



def _lag_row(run_id: str, what: str, late: dict[str, list[float]], final: dict[str, list[float]],
             defaults: dict[str, list[float]] | None) -> list[str]:
    """A run's row of the lag table; its p tests its late episode cost against the ``defaults``' (none on them)."""
    p = "" if defaults is None else fmt_p(compare(run_id, late["episode_cost"], "cpo", defaults["episode_cost"],
                                                  "less").numbers)
    above = late["above"]
    return [f"`{run_id}`", what, fmt_ms(final["episode_cost"]), fmt_ms(late["episode_cost"]), p,
            f"{np.mean(above):.0%} ({min(above):.0%}-{max(above):.0%})", fmt_ms(late["cost_estimate"]),
            fmt_ms(final["return"])]


REPORT = Report("velocity/summary.md", report_markdown)
write_report = REPORT.write
