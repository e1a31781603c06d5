#!/usr/bin/env python
"""Write ``docs/api.md`` from the docstrings and signatures of the public API (``python scripts/api_docs.py``).

The page is generated, never edited by hand: ``tests/run/test_api_docs.py`` fails when the committed page
differs from what this script makes of the code, so the reference cannot drift from the signatures.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

INTRO = """# API reference

Generated from the docstrings by `python scripts/api_docs.py`; do not edit by hand. Two import packages:
`envs_jax` (environments; pure functions, never imports `mcpo_jax`) and `mcpo_jax` (configuration, the
algorithm, the runner, evaluation, checkpoints, the paper's experiments, the `mcpo` command). Every public
entry checks its input before anything compiles and raises `ValueError` naming the bad field and what is
allowed. Equation numbers refer to the MCPO paper.

```python
import jax
import envs_jax
from mcpo_jax import Config, make_train, run

env, params = envs_jax.make("LakeWorld", unsafe_reward=-500.0)
config = Config(algo="mcpo", num_envs=64, num_steps=100, num_iterations=20, delta=0.2)
train = jax.jit(jax.vmap(make_train(config, env, params)))
state, metrics = train(jax.random.split(jax.random.PRNGKey(0), 4))
result = run(config, "LakeWorld", grid={"unsafe_reward": [0.0, -500.0]}, seeds=4, out="runs/lake")
```
"""

#: (module, names, title): the documented API, in reading order.
SECTIONS: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("envs_jax", ("make", "registered", "register"), "Environments"),
    ("envs_jax.core", ("Env", "Box", "Discrete"), "Env base class and spaces"),
    ("envs_jax.contract", ("check_env",), "The env contract"),
    ("envs_jax.gymnax_env", ("from_gymnax", "to_gymnax", "make_gymnax", "pendulum_overspeed", "GymnaxView"),
     "gymnax adapters"),
    ("envs_jax.brax_env", ("from_brax", "make_brax", "BACKENDS"), "Brax adapter"),
    ("mcpo_jax.config", ("Config", "HyperParams", "TRACEABLE"), "Configuration"),
    ("mcpo_jax.algo.update", ("make_train", "make_static", "init", "update", "run_updates", "collect", "estimate",
                              "policy_batch",
                              "surrogate_gradients", "fisher_product",
                              "conjugate_gradient", "step_and_search", "line_search", "policy_step", "fit_values",
                              "ValueFit", "policy", "METRICS"),
     "Algorithm 1"),
    ("mcpo_jax.algo.estimators", ("RewardModel", "CostModel", "reward_model", "cost_model"),
     "CPO's and MCPO's estimators"),
    ("mcpo_jax.algo.constraint", ("constraint_value", "life_table", "life_table_value"), "The constraint value c"),
    ("mcpo_jax.algo.distributions", ("PolicyDist", "for_space", "log_prob", "kl",
                                     "categorical_log_prob", "categorical_kl"), "Policy distributions"),
    ("mcpo_jax.algo.obs_norm", ("ObsStats", "merge", "normaliser"), "Running observation statistics"),
    ("mcpo_jax.algo.advantages", ("gae", "masked_gae", "masked_mc"), "Advantage estimators"),
    ("mcpo_jax.algo.reward_heads", ("head_targets", "head_discounts", "head_loss"), "Reward heads"),
    ("mcpo_jax.algo.trust_region", ("fisher_vector_product", "conjugate_gradient", "cpo_direction", "line_search"),
     "Trust region"),
    ("mcpo_jax.algo.evaluate", ("evaluate", "eval_row", "deterministic_trajectory", "vector_field", "risk_free",
                                "has_risk_free"), "Evaluation"),
    ("mcpo_jax.runner.loop", ("run", "Chunk", "Interrupted"), "Runs: seeds x grids"),
    ("mcpo_jax.runner.spec", ("plan_run", "Plan", "run_env", "run_spec", "same_run", "validate_grid", "seed_keys",
                              "row_inputs", "read_config_file"), "What a run is: its plan, grid and spec"),
    ("mcpo_jax.runner.folder", ("load_run", "Run", "evaluate_run"), "Run folders: load, evaluate"),
    ("mcpo_jax.runner.devices", ("select_devices", "layout", "Layout", "map_rows", "compile_rows", "put", "to_host",
                                 "use_host_devices"), "Rows over devices"),
    ("mcpo_jax.runner.sweep", ("sweep",), "Sweeps"),
    ("mcpo_jax.runner.loggers", ("make", "scalars", "LOGGERS"), "Streaming logs: TensorBoard, W&B"),
    ("mcpo_jax.runner.lock", ("hold", "FolderLocked"), "One writer per run folder"),
    ("mcpo_jax.runner.checkpoint", ("save", "load", "read_meta", "read_arrays", "leaf_names"), "Checkpoints"),
    ("mcpo_jax.runner.compile_cache", ("enable",), "Compilation cache"),
    ("mcpo_jax.runner.distributed", ("initialize", "check", "agree", "any_signal", "finish"), "Several processes"),
    ("mcpo_jax.report.run_plots", ("plot_runs",), "Figures of run folders"),
    ("mcpo_jax.report.provenance", ("provenance", "provenance_text"), "Provenance"),
    ("mcpo_jax.report.significance", ("welch_t_test", "welch_diff_ci", "mean_ci"), "Statistics"),
    ("mcpo_jax.experiments.reproduce", ("run_experiment", "train_runs", "evaluate_runs", "draw_figures",
                                        "write_result", "write_reports", "reproduce"), "The paper's experiments"),
    ("mcpo_jax.experiments.claims", ("check_claims",), "Claims"),
    ("mcpo_jax.experiments.reports", ("Report", "write_report"), "Reports"),
    ("mcpo_jax.report.markdown", ("table",), "Markdown tables"),
    ("mcpo_jax.experiments.summary", ("write_summary",), "summary.md"),
    ("mcpo_jax.experiments.table1_report", ("write_table1",), "Table 1"),
)


def _signature(fn: object) -> str:
    """``inspect.signature`` with the string annotations (``from __future__ import annotations``) unquoted."""
    sig = inspect.signature(fn)
    parts, star = [], False
    for p in sig.parameters.values():
        if p.kind is p.KEYWORD_ONLY and not star:
            parts.append("*")
            star = True
        if p.kind is p.VAR_POSITIONAL:
            star = True
        text = {p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "") + p.name
        if p.annotation is not p.empty:
            text += f": {p.annotation if isinstance(p.annotation, str) else inspect.formatannotation(p.annotation)}"
        if p.default is not p.empty:
            text += f" = {p.default!r}"
        parts.append(text)
    ret = sig.return_annotation
    tail = "" if ret is sig.empty else f" -> {ret if isinstance(ret, str) else inspect.formatannotation(ret)}"
    return f"({', '.join(parts)}){tail}"


def _doc(obj: object) -> str:
    return inspect.cleandoc(inspect.getdoc(obj) or "(no docstring)")


def _entry(module: str, name: str) -> str:
    obj = getattr(importlib.import_module(module), name)
    if inspect.isclass(obj):
        head = f"### class `{module}.{name}`"
        parts = [head, "", _doc(obj)]
        if dataclasses.is_dataclass(obj):
            fields = ", ".join(f"`{f.name}`" for f in dataclasses.fields(obj))
            parts += ["", f"Fields: {fields}."]
        methods = [m for m, v in vars(obj).items() if inspect.isfunction(v) and not m.startswith("_")]
        for m in methods:
            fn = getattr(obj, m)
            parts += ["", f"- `{name}.{m}{_signature(fn)}`: {_doc(fn).splitlines()[0]}"]
        return "\n".join(parts)
    if callable(obj):
        return f"### `{module}.{name}{_signature(obj)}`\n\n{_doc(obj)}"
    return f"### `{module}.{name}`\n\n`{obj!r}`"


def render() -> str:
    """The Markdown of ``docs/api.md``."""
    out = [INTRO]
    for module, names, title in SECTIONS:
        out += [f"## {title} (`{module}`)", ""]
        out += [_entry(module, n) + "\n" for n in names]
    return "\n".join(out).rstrip() + "\n"


def main() -> int:
    sys.path.insert(0, str(ROOT))
    path = ROOT / "docs" / "api.md"
    path.write_text(render())
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
