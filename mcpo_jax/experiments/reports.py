"""The one report pipeline: a :class:`Report` names its file and the function that builds its Markdown from a
results folder; :func:`write_report` writes any of them the same way (atomically, so a reader or a kill never
sees half a report). Each experiment names its report's module (``Experiment.report``); the modules here build
the text (``summary``: the paper's Section 5; ``diagnosis``, ``locomotion``, ``velocity``: the experiments
beyond it) from the pieces below, so the reports read alike: the same tables, claim lists, provenance and
throughput lines.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mcpo_jax.atomic import atomic_write_text
from mcpo_jax.experiments.claims import Claim
from mcpo_jax.report.markdown import table
from mcpo_jax.report.provenance import provenance_text

__all__ = ["Report", "write_report", "table", "claim_lines", "result_provenance", "quick_note", "budget",
           "throughput", "steps_per_s"]


@dataclasses.dataclass(frozen=True)
class Report:
    """A report: ``path`` under the results folder, and ``markdown(out)``, its text from the results folder
    ``out`` (what is on disk, run or not)."""

    path: str
    markdown: Callable[[Path], str]

    def write(self, out: str | Path) -> Path:
        """:func:`write_report` of this report (the modules' ``write_report``)."""
        return write_report(self, out)


def write_report(report: Report, out: str | Path) -> Path:
    """Write ``report`` under the results folder ``out`` atomically, from the results on disk; returns its path."""
    path = Path(out) / report.path
    atomic_write_text(path, report.markdown(Path(out)))
    return path


def claim_lines(claim: Claim, where: str = "", text: bool = True) -> list[str]:
    """A claim as a list item (``- **C1 (fig3): SUPPORTED**. <its sentence>``; ``where`` in the brackets,
    the sentence left out without ``text``), then one sub-item per check."""
    head = f"- **{claim.name}{f' ({where})' if where else ''}: {claim.status.upper()}**"
    return [head + (f". {claim.text}" if text else "")] + [f"  - [{ch.status}] {ch.text}" for ch in claim.checks]


def result_provenance(result: dict[str, Any] | None) -> str:
    """The commit and package versions a result was made with (``result["provenance"]``); ``"not run"``
    without a result."""
    return "not run" if result is None else provenance_text(result.get("provenance"))


def quick_note(settings: dict[str, Any]) -> str:
    """What a report appends to a quick result's sizes: it is a smoke test, whatever its numbers say."""
    return " (QUICK: a smoke test, not a result)" if settings["quick"] else ""


def budget(config: dict[str, Any]) -> str:
    """A run's env steps per seed, as its sizes: ``256 envs x 100 steps x 200 iterations = 5.12M env steps per
    seed``."""
    steps = config["num_envs"] * config["num_steps"] * config["num_iterations"]
    return (f"{config['num_envs']} envs x {config['num_steps']} steps x {config['num_iterations']} iterations = "
            f"{steps / 1e6:.3g}M env steps per seed")


def throughput(timing: dict[str, Any]) -> str:
    """What an experiment's recorded time was spent on, after its minutes: ``(45 s compiling), 67,890 env
    steps/s while training``."""
    return (f"({timing['compile_s']:.0f} s compiling), "
            f"{timing['env_steps'] / max(timing['run_s'], 1e-9):,.0f} env steps/s while training")


def steps_per_s(result: dict[str, Any] | None, run_id: str) -> str:
    """One run's training throughput from its experiment's ``timing`` (``n/a`` without it)."""
    t = (result or {}).get("timing", {}).get("runs", {}).get(run_id)
    return f"{t['env_steps'] / t['run_s']:,.0f}" if t and t.get("run_s") else "n/a"

