"""How an experiment's runs are set up: the sizes a command selects (``Settings``, ``PAPER``, ``QUICK``), each
run's ``Config`` (:func:`run_config`), the ``mcpo train`` command that trains it alone (:func:`train_command`) and
what identifies its result on disk (:func:`experiment_settings`, :func:`same_settings`)."""

from __future__ import annotations

import dataclasses
import json
from typing import TYPE_CHECKING, Any

from mcpo_jax.config import Config
from mcpo_jax.runner.spec import run_spec, same_run

if TYPE_CHECKING:  # the records are defined with the experiments; only their fields are read here
    from mcpo_jax.experiments.paper import Experiment, Run

#: Recorded in each result's settings. The evaluation keys themselves come from the seeds
#: (``mcpo_jax.algo.evaluate.EVAL_SALT``).
EVAL_SEED = 20200


@dataclasses.dataclass(frozen=True)
class Settings:
    """What ``--quick`` / the paper mode and the size options select; a size left ``None`` is the
    experiment's own (:func:`resolve`)."""

    quick: bool = False
    seeds: int | None = None
    seed0: int = 0
    num_envs: int | None = None
    num_steps: int | None = None
    iterations: int | None = None
    chunk: int = 10
    eval_episodes: int | None = None
    config_overrides: tuple[tuple[str, Any], ...] = ()


PAPER = Settings()
QUICK = Settings(quick=True, seeds=2, num_envs=32, num_steps=50, iterations=4, chunk=2, eval_episodes=100)
#: Config fields that ``--set`` may not change, and the option that sets them instead.
DEDICATED = {"algo": "the experiment", "delta": "the experiment", "num_iterations": "--iterations",
             "num_envs": "--num-envs", "num_steps": "--num-steps"}


_SIZES = ("seeds", "num_envs", "num_steps", "iterations", "eval_episodes")


def resolve(exp: Experiment, settings: Settings) -> Settings:
    """``settings`` with every size left ``None`` set to the experiment's own."""
    own = {"seeds": exp.seeds, "num_envs": exp.num_envs, "num_steps": exp.num_steps, "iterations": exp.iterations,
           "eval_episodes": exp.eval_episodes}
    return dataclasses.replace(settings, **{k: own[k] for k in _SIZES if getattr(settings, k) is None})


#: The batch sizes of a run, as ``Settings`` names them and as ``Config`` does.
BATCH_SIZES = (("num_envs", "num_envs"), ("num_steps", "num_steps"), ("iterations", "num_iterations"))


def run_config(exp: Experiment, run: Run, settings: Settings) -> Config:
    """The validated ``Config`` of one run under ``settings``: the settings' sizes, the experiment's fields, the
    ``--set`` overrides, then the run's own fields (a run may have its own batch sizes, as the episode-aligned
    ablations do). Under ``--quick`` the quick sizes come last: a smoke run is small whatever the run asks."""
    settings = resolve(exp, settings)
    config = Config(algo=run.algo, num_envs=settings.num_envs, num_steps=settings.num_steps,
                    num_iterations=settings.iterations, delta=run.delta)
    config = config.replace(**dict(exp.config)).replace(**dict(settings.config_overrides)).replace(**dict(run.config))
    if settings.quick:
        config = config.replace(**{field: getattr(settings, name) for name, field in BATCH_SIZES})
    return config


#: Flags of ``mcpo train`` for Config fields that have one (the others go through ``--set``).
_TRAIN_FLAGS = {"advantage": "--advantage"}


def _flag_value(value: Any) -> str:
    """A Config value as ``--set`` reads it back (JSON for booleans, ``true``, and for sizes, ``[128,128]``)."""
    if isinstance(value, (tuple, list)):
        return json.dumps(list(value), separators=(",", ":"))
    return json.dumps(value) if isinstance(value, bool) else str(value)


def train_command(exp: Experiment, run: Run, settings: Settings, out: str) -> str:
    """The ``mcpo train`` command that trains ``run`` of ``exp`` alone under ``settings``, into ``out``: the
    same Config (:func:`run_config`), env overrides and seeds, so the same bits as the experiment's run."""
    s = resolve(exp, settings)
    fields = {**dict(exp.config), **dict(s.config_overrides), **dict(run.config)}
    parts = [f"mcpo train --env {run.env} --algo {run.algo}"]
    parts += [f"--env-set {k}={v:g}" for k, v in run.overrides]
    parts += [f"--delta {run.delta:g} --seeds {s.seeds} --num-envs {fields.pop('num_envs', s.num_envs)}",
              f"--num-steps {fields.pop('num_steps', s.num_steps)} "
              f"--iterations {fields.pop('num_iterations', s.iterations)}"]
    if s.seed0:
        parts.append(f"--seed0 {s.seed0}")
    if s.eval_episodes:  # part of the run's identity: the same folder as the experiment's run
        parts.append(f"--eval-episodes {s.eval_episodes}")
    parts += [f"{_TRAIN_FLAGS[k]} {v}" if k in _TRAIN_FLAGS else f"--set {k}={_flag_value(v)}"
              for k, v in fields.items()]
    return " ".join(parts + ["--host-devices 2", f"--out {out}"])


def experiment_settings(exp: Experiment, settings: Settings) -> dict[str, Any]:
    """What identifies an experiment's result on disk (compared before reusing it)."""
    settings = resolve(exp, settings)
    rec = {"experiment": exp.name, "quick": settings.quick, "seeds": settings.seeds, "seed0": settings.seed0,
           "eval_episodes": settings.eval_episodes, "eval_seed": EVAL_SEED, "final_window": exp.final_window,
           "runs": {run.run_id: run_spec(run_config(exp, run, settings), run.env, run.env_overrides(),
                                         settings.seeds, settings.seed0) for run in exp.runs}}
    return json.loads(json.dumps(rec))


def same_settings(saved: Any, current: dict[str, Any]) -> bool:
    """Whether a result on disk was made with ``current``'s settings: equal, with each run's spec compared as
    the runner compares them (``runner.spec.same_run``: a Config field added later reads as its default)."""
    if saved == current:
        return True
    if not isinstance(saved, dict) or set(saved) != set(current) or not isinstance(saved.get("runs"), dict):
        return False
    if any(saved[k] != current[k] for k in current if k != "runs") or set(saved["runs"]) != set(current["runs"]):
        return False
    return all(same_run(saved["runs"][r], current["runs"][r]) for r in current["runs"])
