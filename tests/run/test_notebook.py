"""The quickstart notebook: it is in sync with its script, it is committed with the outputs of one run top to
bottom on a fresh kernel (an install cell first), the script runs (shrunk by ``MCPO_QUICKSTART_FAST=1``) and
writes its figures, and the README's figures exist. ``-m slow`` also runs the notebook itself on a fresh
kernel (nbclient, in fast mode) when nbclient and ipykernel are installed."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
FIGURES = ("learning_curves.png", "vector_field.png")
PNG = b"\x89PNG\r\n\x1a\n"


def _builder() -> ModuleType:
    spec = importlib.util.spec_from_file_location("build_notebook", EXAMPLES / "build_notebook.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_notebook_is_built_from_the_script() -> None:
    build = _builder()
    script = (EXAMPLES / "quickstart.py").read_text()
    text = (EXAMPLES / "quickstart.ipynb").read_text()
    assert build.strip(text) == build.notebook(script), "run python examples/build_notebook.py --execute"
    nb = json.loads(text)
    assert nb["nbformat"] == 4 and nb["cells"][0]["cell_type"] == "markdown"
    code = "".join("".join(c["source"]) + "\n" for c in nb["cells"] if c["cell_type"] == "code")
    assert "run(config" in code and "vector_field(" in code and "savefig" in code
    compile(code, "quickstart.ipynb", "exec")  # the notebook's code is valid Python
    # and the builder notices a change
    assert build.notebook(script + "\n# %%\nprint(1)\n") != build.strip(text)


def test_notebook_is_committed_run_top_to_bottom_with_an_install_cell() -> None:
    nb = json.loads((EXAMPLES / "quickstart.ipynb").read_text())
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    install = "".join(code[0]["source"])
    assert "pip" in install and "install" in install and "find_spec(\"mcpo_jax\")" in install
    # executed once, in order, on one kernel: counts 1..n, every cell with output, no errors
    assert [c["execution_count"] for c in code] == list(range(1, len(code) + 1))
    outputs = [o for c in code for o in c["outputs"]]
    assert all(c["outputs"] for c in code)
    assert not [o for o in outputs if o["output_type"] == "error"]
    assert sum("image/png" in o.get("data", {}) for o in outputs) == 2  # the two figures
    text = "".join("".join(o.get("text", "")) for o in outputs)
    assert "seed 0: return" in text and "fast mode" not in text  # the full run, not the tests' shrunk one
    assert "Warning" not in text and "Traceback" not in text


@pytest.mark.slow
def test_notebook_runs_top_to_bottom_on_a_fresh_kernel(sub_env: dict[str, str], tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("nbclient", reason="running the notebook needs nbclient and ipykernel")
    pytest.importorskip("ipykernel", reason="running the notebook needs nbclient and ipykernel")
    build = _builder()
    for key, value in dict(sub_env, MCPO_QUICKSTART_FAST="1", MCPO_QUICKSTART_FIGURES=str(tmp_path)).items():
        monkeypatch.setenv(key, value)  # the kernel inherits this process's environment
    ran = json.loads(build.execute(build.notebook((EXAMPLES / "quickstart.py").read_text())))
    code = [c for c in ran["cells"] if c["cell_type"] == "code"]
    assert [c["execution_count"] for c in code] == list(range(1, len(code) + 1))
    assert not [o for c in code for o in c["outputs"] if o["output_type"] == "error"]
    assert sorted(p.name for p in tmp_path.glob("*.png")) == sorted(FIGURES)


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_quickstart_script_runs_and_saves_its_figures(sub_env: dict[str, str], tmp_path: Path) -> None:
    figures = tmp_path / "figures"
    env = dict(sub_env, MCPO_QUICKSTART_FAST="1", MCPO_QUICKSTART_FIGURES=str(figures))
    proc = subprocess.run([sys.executable, str(EXAMPLES / "quickstart.py")], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "fast mode" in proc.stdout and "seed 1:" in proc.stdout
    assert "RuntimeWarning" not in proc.stderr, proc.stderr[-2000:]
    for name in FIGURES:
        data = (figures / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000, name


def test_readme_figures_exist() -> None:
    """Made by running the notebook (or ``python examples/quickstart.py``) in full."""
    for name in FIGURES:
        path = EXAMPLES / "figures" / name
        assert path.exists(), f"{path} is missing: run python examples/quickstart.py"
        assert path.read_bytes().startswith(PNG)
