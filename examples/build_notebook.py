"""Build ``quickstart.ipynb`` from ``quickstart.py`` (the script is the source; the notebook is generated).

Cells are separated by lines starting with ``# %%``; ``# %% [markdown]`` starts a markdown cell whose lines
lose their leading ``# ``. The notebook is written without outputs, in nbformat 4.5, with plain ``json``
(no Jupyter needed).

    python examples/build_notebook.py           # rewrite examples/quickstart.ipynb
    python examples/build_notebook.py --check   # exit 1 if the notebook is out of date
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "quickstart.py"
NOTEBOOK = HERE / "quickstart.ipynb"


def _source(lines: list[str]) -> list[str]:
    while lines and not lines[0].strip():
        lines = lines[1:]
    while lines and not lines[-1].strip():
        lines = lines[:-1]
    return [line + "\n" for line in lines[:-1]] + lines[-1:]


def cells(script: str) -> list[dict[str, Any]]:
    """The notebook cells of ``script`` (percent format)."""
    out: list[dict[str, Any]] = []
    kind, lines = None, []

    def flush() -> None:
        if kind is None:
            return
        body = [ln[2:] if ln.startswith("# ") else ln.lstrip("#") for ln in lines] if kind == "markdown" else lines
        cell: dict[str, Any] = {"cell_type": kind, "id": f"cell-{len(out)}", "metadata": {}, "source": _source(body)}
        if kind == "code":
            cell.update(execution_count=None, outputs=[])
        out.append(cell)

    for line in script.splitlines():
        if line.startswith("# %%"):
            flush()
            kind, lines = ("markdown" if "[markdown]" in line else "code"), []
        elif kind is not None:
            lines.append(line)
    flush()
    return out


def notebook(script: str) -> str:
    """The ``.ipynb`` text for ``script``."""
    nb = {
        "cells": cells(script),
        "metadata": {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
                     "language_info": {"name": "python"}},
        "nbformat": 4,
        "nbformat_minor": 5,
    }
    return json.dumps(nb, indent=1, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check that the notebook is up to date")
    args = parser.parse_args(argv)
    text = notebook(SCRIPT.read_text())
    if args.check:
        if not NOTEBOOK.exists() or NOTEBOOK.read_text() != text:
            print(f"{NOTEBOOK} is out of date; run python {Path(__file__).name}", file=sys.stderr)
            return 1
        return 0
    NOTEBOOK.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
