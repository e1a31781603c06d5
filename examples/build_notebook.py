"""Build ``quickstart.ipynb`` from ``quickstart.py`` (the script is the source; the notebook is generated).

Cells are separated by lines starting with ``# %%``; ``# %% [markdown]`` starts a markdown cell whose lines
lose their leading ``# ``. The notebook is nbformat 4.5, written with plain ``json``. ``--execute`` runs it
top to bottom on a fresh kernel (nbclient, with ``examples/`` as the working folder) and writes it with its
outputs, as it is committed; :func:`strip` drops the outputs again, for the check against the script.

    python examples/build_notebook.py --execute  # rebuild, run on a fresh kernel, write with the outputs
    python examples/build_notebook.py           # rewrite examples/quickstart.ipynb without outputs
    python examples/build_notebook.py --check   # exit 1 if the notebook (outputs aside) is out of date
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


METADATA = {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
            "language_info": {"name": "python"}}


def _text(nb: dict[str, Any]) -> str:
    return json.dumps(nb, indent=1, ensure_ascii=False) + "\n"


def notebook(script: str) -> str:
    """The ``.ipynb`` text for ``script`` (no outputs)."""
    return _text({"cells": cells(script), "metadata": METADATA, "nbformat": 4, "nbformat_minor": 5})


def strip(text: str) -> str:
    """A notebook's text without what running it added (outputs, execution counts, metadata): for a notebook
    built by :func:`notebook` and then executed, ``strip`` gives the built text back."""
    nb = json.loads(text)
    out = []
    for cell in nb["cells"]:
        kept = {"cell_type": cell["cell_type"], "id": cell["id"], "metadata": {}, "source": cell["source"]}
        if cell["cell_type"] == "code":
            kept.update(execution_count=None, outputs=[])
        out.append(kept)
    return _text({"cells": out, "metadata": METADATA, "nbformat": nb["nbformat"],
                  "nbformat_minor": nb["nbformat_minor"]})


def execute(text: str, timeout: int = 900) -> str:
    """Run the notebook ``text`` top to bottom on a fresh kernel (working folder ``examples/``) and return it
    with its outputs. Needs nbclient, nbformat and ipykernel."""
    import nbclient
    import nbformat

    nb = nbformat.reads(text, as_version=4)
    nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(HERE)}}).execute()
    ran = json.loads(nbformat.writes(nb))
    out = json.loads(text)  # the built cells as they are, plus what running them gave (no run timestamps)
    for cell, done in zip(out["cells"], ran["cells"], strict=True):
        if cell["cell_type"] == "code":
            cell.update(execution_count=done["execution_count"], outputs=done["outputs"])
    return _text(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check that the notebook is up to date")
    parser.add_argument("--execute", action="store_true", help="run it on a fresh kernel and keep the outputs")
    args = parser.parse_args(argv)
    text = notebook(SCRIPT.read_text())
    if args.check:
        if not NOTEBOOK.exists() or strip(NOTEBOOK.read_text()) != text:
            print(f"{NOTEBOOK} is out of date; run python {Path(__file__).name} --execute", file=sys.stderr)
            return 1
        return 0
    NOTEBOOK.write_text(execute(text) if args.execute else text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
