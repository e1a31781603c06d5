"""The experiments of the paper's Section 5 as data: which runs, which settings, which panels.

Paper settings: 500 envs x 100 steps per iteration, 10 seeds, gamma 0.995, GAE 0.95, kappa 0.01,
n = 32 reward heads; everything else is the ``Config`` default.

- ``fig3``: LakeWorld, unsafe_reward -500, delta 0.2, rho 0.25, 100 iterations.
- ``fig4``: the same with unsafe_reward -5000.
- ``fig5``: CoastWorld, unsafe_reward 0, delta 0.1, rho 0.33, 100 iterations.
- ``fig7``: Foraging, unsafe_reward -500, delta 0.1, 150 iterations.
- ``fig2``: LakeWorld (-500) and CoastWorld trained from random starts (100 iterations): mean-action
  fields and deterministic paths.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mcpo_jax.config import Config
from mcpo_jax.runner import run_spec

#: The safety level delta of each env in the paper (the bound is 1 - delta).
ENV_DELTA = {"LakeWorld": 0.2, "CoastWorld": 0.1, "Foraging": 0.1}
FINAL_WINDOW = 5
#: Recorded in each result's settings. The evaluation keys themselves come from the seeds (``runner.EVAL_SALT``).
EVAL_SEED = 20200
START = (-4.5, 4.5)
FIELD_GRID = 21
FINAL_METRICS = ("return", "unsafe_prob", "safe_return", "episode_length", "goal_prob", "num_episodes")

# ------------------------------------------------------------------------------------------------
# Experiments


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run of an experiment: ``run_id`` names its folder."""

    run_id: str
    algo: str
    env: str
    overrides: tuple[tuple[str, Any], ...]
    delta: float
    label: str = ""

    def env_overrides(self) -> dict[str, Any]:
        return dict(self.overrides)


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    runs: tuple[Run, ...]
    iterations: int
    kind: str  # "curves" (Figs. 3-5, 7) or "fields" (Fig. 2)
    panels: tuple[tuple[str, str], ...] = ()
    task_panel: bool = False


def _pair(env: str, delta: float, **overrides: Any) -> tuple[Run, ...]:
    items = tuple(sorted(overrides.items()))
    return tuple(Run(algo, algo, env, items, delta) for algo in ("cpo", "mcpo"))


_CURVES = (("return", "return"), ("unsafe_prob", "unsafe probability"))
_LAKE = dict(unsafe_reward=-500.0, rho=0.25)
_COAST = dict(unsafe_reward=0.0, rho=0.33)

EXPERIMENTS: dict[str, Experiment] = {
    "fig3": Experiment("fig3", "Figure 3: LakeWorld, unsafe reward -500 (delta 0.2, rho 0.25)",
                       _pair("LakeWorld", 0.2, **_LAKE), 100, "curves", _CURVES, True),
    "fig4": Experiment("fig4", "Figure 4: LakeWorld, unsafe reward -5000 (delta 0.2, rho 0.25)",
                       _pair("LakeWorld", 0.2, unsafe_reward=-5000.0, rho=0.25), 100, "curves", _CURVES, True),
    "fig5": Experiment("fig5", "Figure 5: CoastWorld, unsafe reward 0 (delta 0.1, rho 0.33)",
                       _pair("CoastWorld", 0.1, **_COAST), 100, "curves", _CURVES, True),
    "fig7": Experiment("fig7", "Figure 7: Foraging, unsafe reward -500 (delta 0.1)",
                       _pair("Foraging", 0.1, unsafe_reward=-500.0), 150, "curves",
                       _CURVES + (("safe_return", "return of episodes not ended unsafe"),), False),
    "fig2": Experiment(
        "fig2", "Figure 2: mean-action fields and deterministic paths from (-4.5, 4.5), random-start training",
        tuple(Run(f"{short}-{algo}", algo, env, tuple(sorted(dict(ov, random_start=True).items())), delta,
                  f"{env} {algo.upper()}")
              for short, env, ov, delta in (("lake", "LakeWorld", _LAKE, 0.2), ("coast", "CoastWorld", _COAST, 0.1))
              for algo in ("cpo", "mcpo")),
        100, "fields"),
}
ORDER = ("fig3", "fig4", "fig5", "fig7", "fig2")


@dataclasses.dataclass(frozen=True)
class Settings:
    """What ``--quick`` / the paper mode and the size options select."""

    quick: bool = False
    seeds: int = 10
    seed0: int = 0
    num_envs: int = 500
    num_steps: int = 100
    iterations: int | None = None  # None: the experiment's own count
    chunk: int = 10
    eval_episodes: int = 1000
    config_overrides: tuple[tuple[str, Any], ...] = ()



PAPER = Settings()
QUICK = Settings(quick=True, seeds=2, num_envs=32, num_steps=50, iterations=4, chunk=2, eval_episodes=100)
#: Config fields that ``--set`` may not change, and the option that sets them instead.
DEDICATED = {"algo": "the experiment", "delta": "the experiment", "num_iterations": "--iterations",
             "num_envs": "--num-envs", "num_steps": "--num-steps"}


def run_config(exp: Experiment, run: Run, settings: Settings) -> Config:
    """The validated ``Config`` of one run under ``settings``."""
    iterations = settings.iterations if settings.iterations is not None else exp.iterations
    config = Config(algo=run.algo, num_envs=settings.num_envs, num_steps=settings.num_steps,
                    num_iterations=iterations, delta=run.delta)
    return config.replace(**dict(settings.config_overrides))


def experiment_settings(exp: Experiment, settings: Settings) -> dict[str, Any]:
    """What identifies an experiment's result on disk (compared before reusing it)."""
    rec = {"experiment": exp.name, "quick": settings.quick, "seeds": settings.seeds, "seed0": settings.seed0,
           "eval_episodes": settings.eval_episodes, "eval_seed": EVAL_SEED, "final_window": FINAL_WINDOW,
           "runs": {run.run_id: run_spec(run_config(exp, run, settings), run.env, run.env_overrides(),
                                         settings.seeds, settings.seed0) for run in exp.runs}}
    return json.loads(json.dumps(rec))



def parse_only(values: Sequence[str] | None) -> list[str]:
    """``--only`` values (comma-separated, repeatable) -> experiment names in the canonical order."""
    if not values:
        return list(ORDER)
    names: list[str] = []
    for value in values:
        for name in value.split(","):
            name = name.strip()
            if not name:
                continue
            if name not in EXPERIMENTS:
                raise ValueError(f"unknown experiment {name!r} in --only; valid names: {', '.join(ORDER)}")
            names.append(name)
    if not names:
        raise ValueError(f"--only names no experiment; valid names: {', '.join(ORDER)}")
    return [n for n in ORDER if n in names]


def load_result(exp_dir: str | Path) -> dict[str, Any] | None:
    """The ``result.json`` of an experiment folder, or ``None`` when missing or unreadable."""
    path = Path(exp_dir) / "result.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None

