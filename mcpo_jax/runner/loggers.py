"""Streaming a run's metrics to TensorBoard or Weights & Biases: callbacks for ``runner.run(callback=...)``.

Each logger receives every chunk (:class:`mcpo_jax.runner.progress.Chunk`) and logs, for every iteration of it, the
mean over seeds of every training metric (NaN seeds, where no episode ended, skipped; a metric with no seed
left is not logged for that iteration), at step = the iteration (0-based, as in ``metrics.csv``). Without a
grid the tag is the metric's name (``return``); with a grid, one tag per point (``return/unsafe_reward=-500``).
``perf/env_steps_per_s`` is logged once per chunk.

- ``tensorboard``: event files under ``OUT/tensorboard`` (tensorboardX, no TensorFlow:
  ``pip install "mcpo-jax[tensorboard]"``).
- ``wandb``: a W&B run in ``OUT/wandb`` whose config is the run's spec (``pip install "mcpo-jax[wandb]"``;
  ``WANDB_MODE=offline`` keeps it on disk).
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: The ``--log`` choices.
LOGGERS = ("tensorboard", "wandb")
EXTRAS = {"tensorboard": ("tensorboardX", "tensorboard"), "wandb": ("wandb", "wandb")}


def check_names(names: Sequence[str]) -> list[str]:
    """Validate ``--log`` names (before anything compiles) and that their package is installed."""
    import importlib.util

    out = []
    for name in names:
        if name not in LOGGERS:
            raise ValueError(f"--log must be among {', '.join(LOGGERS)}; got {name!r}")
        module, extra = EXTRAS[name]
        if importlib.util.find_spec(module) is None:
            raise ValueError(f"--log {name} needs the {module} package: pip install \"mcpo-jax[{extra}]\"")
        if name not in out:
            out.append(name)
    return out


def scalars(chunk: Any) -> Iterator[tuple[int, dict[str, float]]]:
    """``(iteration, {tag: value})`` for every iteration of ``chunk`` (see the module docstring)."""
    shape = tuple(len(chunk.grid[a]) for a in chunk.axes)
    points = list(itertools.product(*(range(n) for n in shape)))
    for i in range(chunk.done - chunk.start):
        values: dict[str, float] = {}
        for name, arr in chunk.metrics.items():
            arr = np.asarray(arr, np.float64)
            for idx in points:
                v = arr[idx + (slice(None), i)]
                v = v[np.isfinite(v)]
                if v.size == 0:
                    continue
                suffix = ",".join(f"{a}={chunk.grid[a][j]:g}" for a, j in zip(chunk.axes, idx, strict=True))
                values[f"{name}/{suffix}" if suffix else name] = float(v.mean())
        yield chunk.start + i, values


class TensorBoard:
    """Event files under ``out/tensorboard``."""

    def __init__(self, out: str | Path):
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(logdir=str(Path(out) / "tensorboard"))

    def __call__(self, chunk: Any) -> None:
        for step, values in scalars(chunk):
            for tag, v in values.items():
                self.writer.add_scalar(tag, v, step)
        self.writer.add_scalar("perf/env_steps_per_s", chunk.env_steps_per_s, chunk.done - 1)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class WandB:
    """A W&B run in ``out/wandb`` (project ``$WANDB_PROJECT``, default ``mcpo-jax``)."""

    def __init__(self, out: str | Path, name: str):
        self.out, self.name, self.run = Path(out), name, None

    def __call__(self, chunk: Any) -> None:
        if self.run is None:  # started at the first chunk, whose spec is the run's config
            import wandb

            self.out.mkdir(parents=True, exist_ok=True)
            self.run = wandb.init(project=os.environ.get("WANDB_PROJECT", "mcpo-jax"), dir=str(self.out),
                                  name=self.name, config=chunk.spec, reinit="create_new")
        for step, values in scalars(chunk):
            if step == chunk.done - 1:
                values = dict(values, **{"perf/env_steps_per_s": chunk.env_steps_per_s})
            self.run.log(values, step=step)

    def close(self) -> None:
        if self.run is not None:
            self.run.finish()


class Loggers:
    """Several loggers as one ``callback``; ``close()`` ends them all."""

    def __init__(self, loggers: Sequence[Any]):
        self.loggers = list(loggers)

    def __call__(self, chunk: Any) -> None:
        for logger in self.loggers:
            logger(chunk)

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()


def make(names: Sequence[str], out: str | Path, name: str | None = None) -> Loggers:
    """The loggers ``names`` (among :data:`LOGGERS`) writing for the run folder ``out``."""
    made: list[Callable[[Any], None]] = []
    for n in check_names(names):
        made.append(TensorBoard(out) if n == "tensorboard" else WandB(out, name or Path(out).name))
    return Loggers(made)
