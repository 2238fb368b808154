"""The floor plan holds: layers import only downwards, and the protocol stays light."""

from __future__ import annotations

import ast
import json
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


def heavy_modules_after(imports: str, heavy: tuple[str, ...]) -> list[str]:
    """Which of `heavy` a fresh interpreter has imported after `import <imports>`."""
    code = (f"import json, sys, {imports}; "
            f"print(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, check=True, cwd=ROOT)
    return json.loads(done.stdout)


def test_the_wire_format_imports_neither_the_simulator_nor_torch():
    assert heavy_modules_after("common.protocol.wire, common.protocol.routes",
                               ("gymnasium", "pybullet", "torch", "cv2")) == []


def test_the_torch_path_never_needs_onnx():
    """ONNX is an optional extra: importing every role, the service and the export command
    imports neither onnxruntime nor onnxscript (only `--onnx` and `export-onnx` do)."""
    roles = ("actors.main, learner.main, learner.checkpoint, evaluator.main, deploy.cli, "
             "deploy.policy_service")
    assert heavy_modules_after(roles, ("onnxruntime", "onnxscript", "onnx")) == []


def test_test_files_have_unique_names():
    """The tiers are plain folders: pytest imports each test file by its name alone."""
    names = [p.name for p in (ROOT / "tests").rglob("test_*.py")]
    assert len(names) == len(set(names)), sorted(n for n in names if names.count(n) > 1)
