"""docs/api.md cannot drift: it must be exactly what scripts/api_docs.py makes of today's signatures and
docstrings, and every documented name must exist."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _generator():
    spec = importlib.util.spec_from_file_location("api_docs", ROOT / "scripts" / "api_docs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_api_page_matches_the_code() -> None:
    expected = _generator().render()
    got = (ROOT / "docs" / "api.md").read_text()
    assert got == expected, "docs/api.md is stale: run `python scripts/api_docs.py`"


def test_every_public_name_of_the_package_is_documented() -> None:
    import mcpo_jax

    documented = {n for m, names, _ in _generator().SECTIONS for n in names if m.startswith("mcpo_jax")}
    assert set(mcpo_jax.__all__) <= documented | {"HyperParams", "Config"}
    for name in mcpo_jax.__all__:
        assert getattr(mcpo_jax, name) is not None
