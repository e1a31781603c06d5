"""``scripts/mutation_check.py`` plants each bug by replacing a snippet of the source: every snippet must still be
in its file exactly once (a refactor that rewrites the line leaves the check unable to run), and every hint test
file must exist."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("mutation_check", ROOT / "scripts" / "mutation_check.py")
mutation_check = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = mutation_check  # its dataclasses look their module up
_spec.loader.exec_module(mutation_check)


def test_every_mutation_finds_its_snippet_once_and_its_hint_tests() -> None:
    found = {m.name: (ROOT / m.file).read_text().count(m.old) for m in mutation_check.MUTATIONS}
    assert found == {m.name: 1 for m in mutation_check.MUTATIONS}
    missing = [h for m in mutation_check.MUTATIONS for h in m.hint if not (ROOT / h).exists()]
    assert missing == []
    assert all(m.new != m.old for m in mutation_check.MUTATIONS)
