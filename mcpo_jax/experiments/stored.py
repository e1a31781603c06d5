"""An experiment's stored results, read back: ``result.json``, a run folder's ``metrics.json`` and ``eval.json``,
and the final window every report averages (:func:`final_values`)."""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: Iterations averaged into a seed's final value, unless an experiment names its own (``Experiment.final_window``).
FINAL_WINDOW = 5
#: The metrics whose final values a result records, unless an experiment names its own.
FINAL_METRICS = ("return", "unsafe_prob", "safe_return", "episode_length", "goal_prob", "num_episodes")


def load_result(exp_dir: str | Path) -> dict[str, Any] | None:
    """The ``result.json`` of an experiment folder, or ``None`` when missing or unreadable."""
    path = Path(exp_dir) / "result.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def load_metrics(run_dir: str | Path) -> dict[str, Any] | None:
    """A run folder's ``metrics.json`` (metric -> ``[seeds, iterations]`` nested lists), or ``None`` before the run
    has finished (the runner writes it with the final evaluation, after the last chunk)."""
    path = Path(run_dir) / "metrics.json"
    return json.loads(path.read_text()) if path.exists() else None


def load_evaluation(run_dir: str | Path) -> dict[str, Any] | None:
    """A run folder's ``eval.json`` (the runner's final evaluation, or ``mcpo eval``'s): ``{"episodes": N,
    "eval": {field: [seeds]}, "mean": {...}}``, the final policies' sampled and mean actions on fresh episodes;
    ``None`` when the folder has none with both parts."""
    path = Path(run_dir) / "eval.json"
    try:
        ev = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return ev if isinstance(ev, dict) and "eval" in ev and "mean" in ev else None


def final_values(metrics: dict[str, np.ndarray], window: int = FINAL_WINDOW,
                 names: Sequence[str] = FINAL_METRICS) -> dict[str, list[float]]:
    """Per-seed mean of the last ``window`` iterations (NaN iterations skipped) of the metrics ``names``."""
    with warnings.catch_warnings():  # a seed whose window has no ended episode is NaN, on purpose
        warnings.simplefilter("ignore", RuntimeWarning)
        return {name: np.nanmean(np.asarray(metrics[name], np.float64)[:, -window:], axis=1).tolist()
                for name in names}

