"""No statement follows a return, raise, break or continue in the same block, in the project's
code and its tests: such code never runs, and in a test it is checks that cannot fail (it
happened: kill_in_flight's checks of the restarted companion sat after its ``return`` from
76a0725 to e630e76). pyflakes and the interpreter say nothing of it."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TREES = ("companion", "sim_bridge", "tests", "benchmarks", "bin")


def unreachable(source: str, name: str = "<source>") -> list[str]:
    """``file:line`` of each statement after a block's return/raise/break/continue."""
    out = []
    for node in ast.walk(ast.parse(source, name)):
        for field in ("body", "orelse", "finalbody"):
            block = getattr(node, field, None)
            if not isinstance(block, list):
                continue
            for st, nxt in zip(block, block[1:]):
                if isinstance(st, (ast.Return, ast.Raise, ast.Break, ast.Continue)):
                    out.append(f"{name}:{nxt.lineno} (after the {type(st).__name__.lower()} on line {st.lineno})")
    return out


def test_the_finder_finds_code_after_a_return():
    src = "def f(x):\n    if x:\n        return 1\n        x += 1\n    for i in x:\n        break\n        print(i)\n"
    assert unreachable(src, "f.py") == ["f.py:4 (after the return on line 3)", "f.py:7 (after the break on line 6)"]
    assert unreachable("def g(x):\n    try:\n        return 1\n    finally:\n        x = 2\n") == []


def test_no_project_code_is_unreachable():
    found = []
    for tree in TREES:
        for path in sorted((ROOT / tree).rglob("*.py")):
            found += unreachable(path.read_text(), str(path.relative_to(ROOT)))
    assert not found, "statements that never run:\n" + "\n".join(found)
