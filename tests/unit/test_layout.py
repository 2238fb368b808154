"""The floor plan holds: layers import only downwards, and the protocol stays light."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ROLES = ("actors", "learner", "evaluator")


def imports_of(package: str) -> dict[str, set[str]]:
    """Each module of `package` -> the top-level packages and `common` modules it imports."""
    found = {}
    for path in (ROOT / package).rglob("*.py"):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
        found[str(path.relative_to(ROOT))] = names
    return found


@pytest.mark.parametrize("package, forbidden", [
    ("common", (*ROLES, "deploy", "bench")),
    ("actors", ("learner", "evaluator", "deploy")),
    ("learner", ("actors", "evaluator", "deploy")),
    ("evaluator", ("actors", "learner", "deploy")),
])
def test_each_layer_imports_only_downwards(package, forbidden):
    wrong = {module: sorted(n for n in names if n.split(".")[0] in forbidden)
             for module, names in imports_of(package).items()}
    assert not {m: n for m, n in wrong.items() if n}


def test_the_wire_format_imports_neither_the_simulator_nor_torch():
    code = ("import sys, common.protocol.wire, common.protocol.routes; "
            "print(sorted(m for m in ('gymnasium', 'pybullet', 'torch', 'cv2') "
            "if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, check=True, cwd=ROOT)
    assert done.stdout.strip() == "[]"
