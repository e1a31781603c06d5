"""The benchmark's Markdown tables: one column list per section, ``(key, header, format spec)``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from mcpo_jax.report import markdown


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str, str]]) -> str:
    """``columns``: (key, header, format spec). ``None`` values print as ``-``."""
    cells = [["-" if (v := row.get(key)) is None else format(v, spec) if spec else str(v) for key, _, spec in columns]
             for row in rows]
    return "\n".join(markdown.table([h for _, h, _ in columns], cells,
                                     ["---:" if spec else "---" for _, _, spec in columns]))


ENV_COLUMNS = (
    ("env", "env", ""),
    ("num_envs", "envs", "d"),
    ("num_steps", "steps", "d"),
    ("compile_s", "compile s", ".2f"),
    ("first_call_s", "first call s", ".3f"),
    ("steady_s", "steady s", ".4f"),
    ("steps_per_s", "env steps/s", ",.0f"),
    ("peak_rss_mib", "peak RSS MiB", ".0f"),
    ("peak_device_mib", "peak device MiB", ".0f"),
)

MATMUL_COLUMNS = (
    ("shape", "shape", ""),
    ("inner", "products / call", "d"),
    ("steady_s", "steady s", ".4f"),
    ("gflops", "GFLOP/s", ".1f"),
)

TRAIN_COLUMNS = (
    ("algo", "algo", ""),
    ("env", "env", ""),
    ("seeds", "seeds", "d"),
    ("devices", "devices", "d"),
    ("value_fit", "value fit", ""),
    ("compile_s", "compile s", ".1f"),
    ("iter_s", "s / iteration", ".3f"),
    ("steps_per_s", "env steps/s", ",.0f"),
    ("ls_candidates", "LS candidates", ".1f"),
    ("collect_s", "collect s", ".3f"),
    ("estimate_s", "estimate s", ".3f"),
    ("surrogate_gradients_s", "g, b s", ".3f"),
    ("conjugate_gradient_s", "H^-1 g, H^-1 b s", ".3f"),
    ("line_search_s", "direction, line search s", ".3f"),
    ("fit_values_s", "value fits s", ".3f"),
    ("update_flops", "update GFLOP", ".3g"),
    ("update_gflops", "update GFLOP/s", ".1f"),
    ("update_peak_share", "share of peak", ".1%"),
    ("peak_rss_mib", "peak RSS MiB", ".0f"),
)

PHASE_COLUMNS = (
    ("algo", "algo", ""),
    ("seeds", "seeds", "d"),
    ("phase", "phase", ""),
    ("s", "s", ".4f"),
    ("gflop", "GFLOP", ".4g"),
    ("xla_gflop", "XLA GFLOP (loops once)", ".4g"),
    ("gtrans", "G transcendentals", ".4g"),
    ("gflops", "GFLOP/s", ".2f"),
    ("peak_share", "share of peak", ".1%"),
    ("loops", "loops corrected", ""),
)

def phase_table_rows(train_rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One table row per train row with phases and phase (GFLOP for the table)."""
    out = []
    for row in train_rows:
        for p in row.get("phases") or ():
            out.append({"algo": row["algo"], "seeds": row["seeds"], **p, "gflop": p["flops"] / 1e9,
                        "xla_gflop": p["xla_flops"] / 1e9, "gtrans": p["transcendentals"] / 1e9,
                        "loops": ", ".join(p["loops"]) or "-"})
    return out


SWEEP_COLUMNS = (
    ("device", "device", ""),
    ("devices", "devices", "d"),
    ("rows", "points x seeds", "d"),
    ("env_steps", "env steps", ",d"),
    ("compile_s", "compile s", ".1f"),
    ("first_run_s", "first run s", ".2f"),
    ("run_s", "steady run s", ".2f"),
    ("steps_per_s", "env steps/s (all points)", ",.0f"),
    ("peak_rss_mib", "peak RSS MiB", ".0f"),
)

DISTRIBUTED_SUMMARY_COLUMNS = (
    ("algo", "algo", ""),
    ("setup", "processes x devices", ""),
    ("rows", "runs", "d"),
    ("steps_per_s", "mean env steps/s", ",.0f"),
    ("vs_one_process", "vs 1 process", ".3f"),
    ("same_bits", "same bits", ""),
)


DISTRIBUTED_COLUMNS = (
    ("algo", "algo", ""),
    ("order", "order", "d"),
    ("setup", "processes x devices", ""),
    ("seeds", "seeds", "d"),
    ("batch", "env steps per seed and iteration", ",d"),
    ("compile_s", "compile s (slowest process)", ".1f"),
    ("iter_s", "s / iteration", ".3f"),
    ("steps_per_s", "env steps/s", ",.0f"),
    ("vs_one_process", "vs 1 process", ".3f"),
    ("same_bits", "same bits", ""),
    ("peak_rss_mib", "peak RSS MiB (per process)", ".0f"),
)
