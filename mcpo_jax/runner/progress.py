"""What a run reports after every chunk: the :class:`Chunk` handed to every callback, and the progress
display, which is one such callback (:class:`Progress`), like the loggers of :mod:`mcpo_jax.runner.loggers`."""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np


class Chunk(NamedTuple):
    """What ``run``'s ``callback`` receives after every chunk, once its checkpoint and ``metrics.csv`` are
    written: the chunk's iterations ``start .. done - 1`` (0-based) of ``total``, their ``metrics`` (name ->
    ``[*shape, seeds, done - start]``), the run's ``axes``, ``grid``, ``seeds``, ``seed0`` and ``spec``, the
    chunk's ``env_steps`` and ``run_s`` (its training time) and ``wall_s`` since the run started."""

    start: int
    done: int
    total: int
    metrics: dict[str, np.ndarray]
    axes: list[str]
    grid: dict[str, list[float]]
    seeds: int
    seed0: int
    spec: dict[str, Any]
    env_steps: int
    run_s: float
    wall_s: float

    @property
    def env_steps_per_s(self) -> float:
        """Env steps per second of training in this chunk (0 when no time was measured)."""
        return self.env_steps / self.run_s if self.run_s > 0 else 0.0


def last_means(metrics: Mapping[str, np.ndarray], names: Sequence[str] = ("return", "unsafe_prob")
               ) -> dict[str, float] | None:
    """The mean over all runs of each metric's last iteration (``metrics[name]`` is ``[..., iterations]``),
    NaN runs skipped; ``None`` when no run ended an episode there (no finite ``return``). A metric NaN in
    every run though episodes ended (``safe_return`` when every episode ended unsafe) is NaN."""
    last = {k: np.asarray(metrics[k])[..., -1] for k in names}
    if "return" in last and not np.isfinite(last["return"]).any():
        return None
    return {k: float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else math.nan for k, v in last.items()}


class Progress:
    """The progress display on stderr (tqdm): iteration, time so far, ETA, env steps/s, and the last
    iteration's mean return and unsafe probability (or that no episode ended in it). The ETA and the rate
    count training time only (compilation excluded)."""

    def __init__(self, total: int, label: str, enabled: bool = True, initial: int = 0):
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, desc=label, disable=not enabled, file=sys.stderr,
                        unit="it", leave=True, mininterval=0.0, dynamic_ncols=False,
                        bar_format="{desc} [{bar:24}] {n_fmt}/{total_fmt} {elapsed}{postfix}")
        self.run_s, self.iterations = 0.0, 0

    def __call__(self, chunk: Chunk) -> None:
        """Advance to ``chunk.done`` and show its rate and last iteration."""
        from tqdm import tqdm

        self.run_s += chunk.run_s
        self.iterations += chunk.done - chunk.start
        eta = tqdm.format_interval((chunk.total - chunk.done) * self.run_s / max(self.iterations, 1))
        means = last_means(chunk.metrics)
        stats = (f"return {means['return']:.2f}, unsafe_prob {means['unsafe_prob']:.3f}" if means
                 else "no episode ended in the last iteration")
        self.bar.set_postfix_str(f"ETA {eta}, {chunk.env_steps_per_s:,.0f} env steps/s, {stats}", refresh=False)
        self.bar.update(chunk.done - self.bar.n)

    def close(self, done: int | None = None) -> None:
        """End the display (at ``done`` iterations, if given: an interrupted run's last finished chunk)."""
        if done is not None and done != self.bar.n:
            self.bar.n = done
            self.bar.refresh()
        self.bar.close()
