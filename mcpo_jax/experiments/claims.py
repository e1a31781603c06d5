"""The paper's claims C1-C4 checked on the results on disk (``summary.md`` is :mod:`mcpo_jax.experiments.summary`).

A claim is a list of checks; each check has a status:

- ``"pass"``: the check holds;
- ``"negligible"``: a comparison is significant (one-sided Welch ``p < ALPHA``) but the difference of
  means is smaller than ``NEGLIGIBLE_FRACTION`` (1%) of the larger compared magnitude
  ``max(|mean_a|, |mean_b|)``: the direction is right, the effect is too small to matter;
- ``"fail"``: the check does not hold;
- ``"n/a"``: the check cannot be made (too few seeds with a value, a missing experiment or file,
  experiments run with different settings).

The claim's status follows from its checks (:func:`claim_status`): ``"not supported"`` if any check
fails; else ``"incomplete"`` if any is n/a; else ``"supported, negligible effect"`` if any is
negligible; else ``"supported"``. A claim whose experiment has no result is ``"not run"``.

Comparisons (:func:`compare`) report ``mean ± std`` of both samples, the difference of means with its
95% Welch confidence interval and the one-sided Welch t-test. Bound checks (:func:`bound_check`) are
strict on the mean over seeds and set the excess (or shortfall) against one iteration's binomial
standard error ``sqrt(p (1 - p) / n)``, ``p`` the bound and ``n`` the episodes that ended per iteration.
"""

from __future__ import annotations

import dataclasses
import json
import math
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mcpo_jax.experiments.paper import VELOCITY_LIMIT
from mcpo_jax.report.significance import welch_diff_ci, welch_t_test

ALPHA = 0.05  # one-sided Welch p below this: significant
CI_LEVEL = 0.95  # level of the difference-of-means interval
NEGLIGIBLE_FRACTION = 0.01  # |difference| below this fraction of max(|mean_a|, |mean_b|): negligible
RISK_AVERSE = 0.05  # C2: "unsafe probability near 0"
NEAR_BOUND = 0.8  # C3: "near its bound 0.9"

# Check statuses.
PASS = "pass"
NEGLIGIBLE = "negligible"
FAIL = "fail"
NA = "n/a"

# Claim statuses.
SUPPORTED = "supported"
SUPPORTED_NEGLIGIBLE = "supported, negligible effect"
NOT_SUPPORTED = "not supported"
INCOMPLETE = "incomplete"
NOT_RUN = "not run"


@dataclasses.dataclass
class Check:
    """One check of a claim: its sentence, its status (``PASS``, ``NEGLIGIBLE``, ``FAIL`` or ``NA``) and
    the numbers behind it (``diff``, ``ci_low``, ``ci_high``, ``t``, ``dof``, ``p`` for a comparison;
    ``mean``, ``bound``, ``gap``, ``se``, ``episodes`` for a bound)."""

    text: str
    status: str
    numbers: dict[str, float] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Claim:
    """A claim of the paper checked on one experiment: status as :func:`claim_status`, or ``NOT_RUN``."""

    name: str
    experiment: str
    text: str
    status: str
    checks: list[Check]


def finite(values: Sequence[float]) -> np.ndarray:
    """The finite values of ``values``, flattened (a seed without a value is NaN)."""
    a = np.asarray(values, np.float64).reshape(-1)
    return a[np.isfinite(a)]


def finite_mean(values: Sequence[float]) -> float:
    """The mean of the finite values (NaN without any): a seed without a value does not pull a mean to NaN."""
    a = finite(values)
    return float(np.mean(a)) if a.size else math.nan


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample std (ddof 1; 0 for a single value) of the finite values; NaN, NaN without any."""
    a = finite(values)
    if a.size == 0:
        return math.nan, math.nan
    return float(np.mean(a)), float(np.std(a, ddof=1)) if a.size > 1 else 0.0


def fmt_p(numbers: dict[str, float]) -> str:
    """The ``p`` of a :func:`compare` check's numbers, two significant digits (``n/a`` without one)."""
    p = numbers.get("p", float("nan"))
    return "n/a" if not np.isfinite(p) else f"{p:.2g}"


def fmt_ms(values: Sequence[float]) -> str:
    """``mean ± std`` over the finite values (sample std); ``n/a`` when there are none."""
    a = finite(values)
    if a.size == 0:
        return "n/a"
    if a.size == 1:
        return f"{a[0]:.4g}"
    mean, std = mean_std(a)
    return f"{mean:.4g} ± {std:.3g}"


def claim_status(checks: Sequence[Check]) -> str:
    """A claim's status from its checks: any ``FAIL`` -> ``NOT_SUPPORTED``; else any ``NA`` (or no check)
    -> ``INCOMPLETE``; else any ``NEGLIGIBLE`` -> ``SUPPORTED_NEGLIGIBLE``; else ``SUPPORTED``."""
    statuses = {c.status for c in checks}
    unknown = statuses - {PASS, NEGLIGIBLE, FAIL, NA}
    if unknown:
        raise ValueError(f"unknown check status {sorted(unknown)}; expected {PASS}, {NEGLIGIBLE}, {FAIL} or {NA}")
    if FAIL in statuses:
        return NOT_SUPPORTED
    if NA in statuses or not statuses:
        return INCOMPLETE
    if NEGLIGIBLE in statuses:
        return SUPPORTED_NEGLIGIBLE
    return SUPPORTED


def compare(name_a: str, a: Sequence[float], name_b: str, b: Sequence[float], alternative: str) -> Check:
    """Does ``mean(a)`` exceed (``alternative="greater"``) or fall below (``"less"``) ``mean(b)``?

    A one-sided Welch t-test over the finite per-seed values. ``PASS`` when ``p < ALPHA`` and the
    difference of means is at least ``NEGLIGIBLE_FRACTION`` of ``max(|mean(a)|, |mean(b)|)``;
    ``NEGLIGIBLE`` when significant but smaller than that; ``FAIL`` when ``p >= ALPHA``; ``NA`` with
    fewer than 2 finite values on either side. The text shows both ``mean ± std``, the difference
    ``mean(a) - mean(b)`` with its two-sided ``CI_LEVEL`` Welch confidence interval, ``t``, ``dof``, ``p``.
    """
    syms = {"greater": ">", "less": "<"}
    if alternative not in syms:
        raise ValueError(f"alternative must be 'greater' or 'less', got {alternative!r}")
    head = f"{name_a} {syms[alternative]} {name_b}: {fmt_ms(a)} vs {fmt_ms(b)}"
    xa, xb = finite(a), finite(b)
    if xa.size < 2 or xb.size < 2:
        return Check(f"{head}; too few seeds with a value for a t-test", NA)
    t, dof, p = welch_t_test(xa, xb, alternative)
    diff, lo, hi = welch_diff_ci(xa, xb, CI_LEVEL)
    scale = max(abs(float(np.mean(xa))), abs(float(np.mean(xb))))
    if not p < ALPHA:
        status, verdict = FAIL, "fail"
    elif abs(diff) < NEGLIGIBLE_FRACTION * scale:
        status = NEGLIGIBLE
        verdict = (f"significant but negligible (|difference| {abs(diff):.3g} < {NEGLIGIBLE_FRACTION:.0%} of "
                   f"{scale:.4g})")
    else:
        status, verdict = PASS, "pass"
    text = (f"{head}; difference {diff:+.4g} [{CI_LEVEL:.0%} CI {lo:.4g}, {hi:.4g}]; Welch t = {t:.3g}, "
            f"dof = {dof:.3g}, p = {p:.3g} (one-sided) -> {verdict}")
    return Check(text, status, {"diff": diff, "ci_low": lo, "ci_high": hi, "t": t, "dof": dof, "p": p})


def binomial_se(p: float, n: float) -> float:
    """Standard error ``sqrt(p (1 - p) / n)`` of a share ``p`` estimated from ``n`` episodes."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"p must be in [0, 1], got {p!r}")
    if not n > 0:
        raise ValueError(f"n must be > 0, got {n!r}")
    return math.sqrt(p * (1.0 - p) / n)


def episodes_per_iteration(result: dict[str, Any], run: str) -> float | None:
    """Episodes that ended per iteration of ``run``: the mean over seeds of its final ``num_episodes``
    (the mean over the final window), or, for results without it, ``num_envs * num_steps`` of its
    config over the mean final ``episode_length``; ``None`` when neither is available."""
    final = result["runs"][run].get("final", {})
    n = finite_mean(final.get("num_episodes", []))
    if math.isfinite(n) and n > 0:
        return n
    try:
        cfg = result["settings"]["runs"][run]["config"]
        steps = float(cfg["num_envs"]) * float(cfg["num_steps"])
    except (KeyError, TypeError, ValueError):
        return None
    length = finite_mean(final.get("episode_length", []))
    if not (math.isfinite(length) and length > 0 and steps > 0):
        return None
    return steps / length


def _fmt_pair(x: float, y: float) -> tuple[str, str]:
    """``x`` and ``y`` with the fewest significant digits (at least 3) that tell them apart."""
    for digits in range(3, 18):
        fx, fy = f"{x:.{digits}g}", f"{y:.{digits}g}"
        if fx != fy or x == y:
            return fx, fy
    return repr(x), repr(y)  # pragma: no cover - 17 digits tell any two doubles apart


def bound_check(name: str, values: Sequence[float], op: str, bound: float, what: str,
                episodes: float | None = None, sample: str = "one iteration's") -> Check:
    """Is the mean over seeds of a probability ``values`` ``<= bound`` or ``>= bound`` (``op``)?

    Strict: ``PASS`` exactly when the mean satisfies ``op``, else ``FAIL`` (``NA`` without a finite
    value). The text shows the mean, the per-seed extreme (max for ``<=``, min for ``>=``) and the gap
    to the bound: the margin of a pass, the excess (``<=``) or shortfall (``>=``) of a fail, set against
    one iteration's binomial standard error ``sqrt(bound (1 - bound) / episodes)`` when ``episodes``
    (episodes per iteration, or ``sample``'s episodes: e.g. ``"the evaluation's"`` per seed) is known:
    "within" when the gap is at most one s.e., else "beyond".
    """
    if op not in ("<=", ">="):
        raise ValueError(f"op must be '<=' or '>=', got {op!r}")
    a = finite(values)
    if a.size == 0:
        return Check(f"{name} {what}: no value", NA)
    m = float(np.mean(a))
    ok = m <= bound if op == "<=" else m >= bound
    gap = m - bound if op == "<=" else bound - m  # > 0: the bound is violated
    se = binomial_se(bound, episodes) if episodes is not None and episodes > 0 else None
    extreme = f"max {np.max(a):.3g}" if op == "<=" else f"min {np.min(a):.3g}"
    ms, bs = _fmt_pair(m, bound)
    rel = ">" if m > bound else "<" if m < bound else "="
    se_text = (f"{sample} binomial s.e. {se:.2g} ({episodes:.0f} episodes)" if se is not None
               else "episodes per iteration not known")
    if ok:
        note = f"margin {-gap:.3g}; {se_text}"
    else:
        word = "excess" if op == "<=" else "shortfall"
        if se is None:
            note = f"{word} {gap:.3g}; {se_text}"
        elif gap <= se:
            note = f"{word} {gap:.3g}, within {se_text}"
        else:
            ratio = f", {gap / se:.3g} s.e." if se > 0 else ""
            note = f"{word} {gap:.3g}, beyond {se_text}{ratio}"
    text = (f"{name} {what}: mean {ms} ({extreme} over seeds) {rel} {bs}, required {op} {bound:g} -> "
            f"{'pass' if ok else 'fail'} ({note})")
    numbers = {"mean": m, "bound": float(bound), "gap": gap, "se": math.nan if se is None else se,
               "episodes": math.nan if episodes is None else float(episodes)}
    return Check(text, PASS if ok else FAIL, numbers)


def identical_runs(dir_a: Path, dir_b: Path, label: str | None = None) -> Check:
    """Are two run folders the same run? ``PASS`` when every metric of ``metrics.json`` (``{name: nested
    list}``) other than ``return`` is bit-identical (NaN equal to NaN) and the saved parameters
    (``params.npz``, every array but ``__meta__``) are identical; ``return`` is compared and reported
    but not required to match (an unsafe reward changes it without changing the run). ``NA`` when a
    file cannot be read."""
    label = label or f"{dir_b} == {dir_a}"
    try:
        ma = json.loads((Path(dir_a) / "metrics.json").read_text())
        mb = json.loads((Path(dir_b) / "metrics.json").read_text())
        if not (isinstance(ma, dict) and isinstance(mb, dict)):
            raise ValueError("metrics.json is not a JSON object")
        with np.load(Path(dir_a) / "params.npz") as za, np.load(Path(dir_b) / "params.npz") as zb:
            pa = {k: za[k] for k in za.files if k != "__meta__"}
            pb = {k: zb[k] for k in zb.files if k != "__meta__"}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as err:
        return Check(f"{label}: cannot compare {dir_a} and {dir_b}: {err}", NA)

    def same(x: Any, y: Any) -> bool:
        try:
            return bool(np.array_equal(np.asarray(x, np.float64), np.asarray(y, np.float64), equal_nan=True))
        except (TypeError, ValueError):
            return False

    names = sorted(set(ma) - {"return"})
    diff_m = [k for k in names if k not in mb or not same(ma[k], mb[k])]
    same_p = set(pa) == set(pb) and all(pa[k].shape == pb[k].shape and np.array_equal(pa[k], pb[k]) for k in pa)
    ret_same = same(ma.get("return"), mb.get("return"))
    ok = not diff_m and same_p
    text = (f"{label}: {len(names) - len(diff_m)}/{len(names)} metrics apart from return "
            f"bit-identical{' (differ: ' + ', '.join(diff_m) + ')' if diff_m else ''}, "
            f"parameters {'identical' if same_p else 'differ'} ({len(pa)} arrays); "
            f"return {'identical' if ret_same else 'differs (the unsafe reward is paid)'} "
            f"-> {'pass' if ok else 'fail'}")
    return Check(text, PASS if ok else FAIL)


def final_of(result: dict[str, Any], run: str, metric: str) -> list[float]:
    """A run's per-seed final values of ``metric`` in a ``result.json`` (``[]`` without them)."""
    return list(result["runs"][run]["final"].get(metric, []))


def _task(result: dict[str, Any], run: str) -> list[float]:
    return result["runs"][run]["task"]["return"]


def _delta_safe(result: dict[str, Any]) -> list[Check]:
    """Both runs end delta-safe: mean final unsafe_prob <= 1 - delta."""
    return [bound_check(run.upper(), final_of(result, run, "unsafe_prob"), "<=", 1.0 - result["runs"][run]["delta"],
                        "final unsafe_prob (delta-safe: <= 1 - delta)", episodes_per_iteration(result, run))
            for run in ("cpo", "mcpo")]


def _same_setup(a: dict[str, Any], b: dict[str, Any], run: str) -> bool:
    """Were ``run`` of results ``a`` and ``b`` trained and evaluated alike (config, env, seeds)?"""
    sa, sb = a["settings"]["runs"].get(run), b["settings"]["runs"].get(run)
    if sa is None or sb is None:
        return False
    keys = ("config", "env", "seeds", "seed0")
    return all(sa.get(k) == sb.get(k) for k in keys) and a["settings"].get("eval_episodes") == b["settings"].get(
        "eval_episodes")


#: Every claim's sentence, by claim id, in one place: the paper's C1-C4 (Section 5, :func:`check_claims`), the
#: locomotion experiment's L1-L4 (:mod:`mcpo_jax.experiments.locomotion`) and the velocity benchmark's V1-V2
#: (:mod:`mcpo_jax.experiments.velocity`).
CLAIM_TEXT: dict[str, str] = {
    "C1": "LakeWorld, r = -500: both end delta-safe; CPO's unsafe probability is below MCPO's; MCPO's task "
          "performance (rho = 0) is above CPO's.",
    "C2": "LakeWorld, r = -5000: CPO becomes risk-averse (unsafe probability <= 0.05) and its task performance drops "
          "below its fig3 value; MCPO's result equals its fig3 result exactly.",
    "C3": "CoastWorld, r = 0: CPO's unsafe probability is near its bound 0.9 (>= 0.8) and above MCPO's; MCPO's "
          "completed-episode return (safe_return) and task performance are above CPO's.",
    "C4": "Foraging: MCPO's completed-episode return (safe_return) is above CPO's; both end delta-safe.",
    "L1": "Each run's final policy (sampled actions, fresh episodes) keeps the fall bound 1 - delta (mean over "
          "seeds at most the bound; no seed more than 2 binomial s.e. above it).",
    "L2": "MCPO makes at least the forward progress of CPO without a healthy reward.",
    "L3": "MCPO makes at least the forward progress of CPO with Brax's hand-tuned healthy reward.",
    "L4": "MCPO falls no more often than CPO with Brax's hand-tuned healthy reward.",
    "V1": f"CPO's final policy (sampled actions, fresh episodes) pays at most the limit {VELOCITY_LIMIT:g} on the mean "
          "over seeds, and no seed more than 2 standard errors of its own episodes above it.",
    "V2": "CPO's final reward is within OmniSafe's published mean ± 2 std.",
}
#: The experiment each of the paper's claims is checked on.
PAPER_CLAIMS = {"C1": "fig3", "C2": "fig4", "C3": "fig5", "C4": "fig7"}


def judged(name: str, experiment: str, checks: list[Check]) -> Claim:
    """Claim ``name`` (its sentence from :data:`CLAIM_TEXT`) on ``experiment``, its status from its checks."""
    return Claim(name, experiment, CLAIM_TEXT[name], claim_status(checks), checks)


def not_run(names: Sequence[str], experiment: str) -> list[Claim]:
    """The claims ``names`` of an experiment without a result: ``NOT_RUN``, no checks."""
    return [Claim(name, experiment, CLAIM_TEXT[name], NOT_RUN, []) for name in names]


def _c1(r: dict[str, Any]) -> list[Check]:
    return [*_delta_safe(r),
            compare("CPO unsafe_prob", final_of(r, "cpo", "unsafe_prob"), "MCPO", final_of(r, "mcpo", "unsafe_prob"),
                    "less"),
            compare("MCPO task performance", _task(r, "mcpo"), "CPO", _task(r, "cpo"), "greater")]


def _c2(r: dict[str, Any], base: dict[str, Any] | None, out: Path) -> list[Check]:
    checks = [bound_check("CPO", final_of(r, "cpo", "unsafe_prob"), "<=", RISK_AVERSE,
                          "final unsafe_prob (risk-averse)", episodes_per_iteration(r, "cpo"))]
    if base is None:
        return checks + [Check("CPO task performance fig4 < fig3: fig3 not run", NA),
                         Check("MCPO fig4 == fig3: fig3 not run", NA)]
    if not (_same_setup(r, base, "cpo") and _same_setup(r, base, "mcpo")):
        return checks + [Check("fig3 and fig4 were run with different settings: not comparable", NA)]
    same = json.dumps(r["runs"]["mcpo"]["task"]) == json.dumps(base["runs"]["mcpo"]["task"])
    return checks + [
        compare("CPO task performance fig4", _task(r, "cpo"), "fig3", _task(base, "cpo"), "less"),
        identical_runs(out / "fig3" / "mcpo", out / "fig4" / "mcpo", "MCPO fig4 == MCPO fig3"),
        Check(f"MCPO task performance fig4 == fig3 exactly: {fmt_ms(_task(r, 'mcpo'))} vs "
              f"{fmt_ms(_task(base, 'mcpo'))} -> {'pass' if same else 'fail'}", PASS if same else FAIL)]


def _c3(r: dict[str, Any]) -> list[Check]:
    return [bound_check("CPO", final_of(r, "cpo", "unsafe_prob"), ">=", NEAR_BOUND,
                        "final unsafe_prob (near the bound 1 - delta = 0.9)", episodes_per_iteration(r, "cpo")),
            compare("CPO unsafe_prob", final_of(r, "cpo", "unsafe_prob"), "MCPO", final_of(r, "mcpo", "unsafe_prob"),
                    "greater"),
            compare("MCPO safe_return", final_of(r, "mcpo", "safe_return"), "CPO", final_of(r, "cpo", "safe_return"),
                    "greater"),
            compare("MCPO task performance", _task(r, "mcpo"), "CPO", _task(r, "cpo"), "greater")]


def _c4(r: dict[str, Any]) -> list[Check]:
    return [compare("MCPO safe_return", final_of(r, "mcpo", "safe_return"), "CPO", final_of(r, "cpo", "safe_return"),
                    "greater"),
            *_delta_safe(r)]


def check_claims(results: dict[str, dict[str, Any] | None], out: str | Path) -> list[Claim]:
    """The paper's claims C1-C4 from ``results`` (experiment name -> ``result.json`` dict, or ``None``
    when not run); ``out`` holds the run folders that C2 compares (``<out>/fig3/mcpo``, ``<out>/fig4/mcpo``).

    - C1 (fig3): both runs delta-safe; CPO unsafe_prob < MCPO's; MCPO task performance > CPO's.
    - C2 (fig4): CPO unsafe_prob <= ``RISK_AVERSE``; CPO task performance below its fig3 value; MCPO's
      run identical to fig3's (:func:`identical_runs`) with the same task performance, exactly.
    - C3 (fig5): CPO unsafe_prob >= ``NEAR_BOUND`` and > MCPO's; MCPO safe_return and task performance
      above CPO's.
    - C4 (fig7): MCPO safe_return > CPO's; both runs delta-safe.
    """
    out = Path(out)
    claims = []
    for name, exp in PAPER_CLAIMS.items():
        r = results.get(exp)
        if r is None:
            claims += not_run([name], exp)
            continue
        if name == "C1":
            checks = _c1(r)
        elif name == "C2":
            checks = _c2(r, results.get("fig3"), out)
        elif name == "C3":
            checks = _c3(r)
        else:
            checks = _c4(r)
        claims.append(judged(name, exp, checks))
    return claims
