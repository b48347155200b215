"""The servo side apart from the simulator side.

Everything that reads ground truth (the station, the ideal camera, pose sensors, image
binning, views, metrics, the target's geometry) lives in ``uvs.diagrams`` or
``uvs.models.target_model``; no servo module may import it, directly or through
another module.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

import uvs.systems

SYSTEMS_DIR = Path(uvs.systems.__file__).resolve().parent
SERVO_MODULES = sorted(p for p in SYSTEMS_DIR.glob("*.py"))
# Modules the servo side may import from outside uvs.systems: the model files' locator
# and the marks' colours (what a detector must know), never the marks' positions.
ALLOWED_OUTSIDE = {"uvs.models", "uvs.models.target_appearance"}
FORBIDDEN_PREFIXES = ("uvs.diagrams", "uvs.models.target_model", "uvs.cli", "uvs.run", "uvs.demo", "uvs.figures",
                      "uvs.render", "uvs.bench")


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def _imports(path: Path) -> set[str]:
    """Absolute names of every module a file imports (also inside functions)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = ("uvs.systems" + (f".{node.module}" if node.module else "")) if node.level else node.module
            names.add(base)
            # ``from package import module`` imports the module.
            names.update(f"{base}.{a.name}" for a in node.names if _is_module(f"{base}.{a.name}"))
    return names


def _violations(names: set[str]) -> list[str]:
    return sorted(n for n in names if n.startswith("uvs.") and not n.startswith("uvs.systems")
                  and n not in ALLOWED_OUTSIDE)


@pytest.mark.parametrize("path", SERVO_MODULES, ids=lambda p: p.name)
def test_no_servo_module_imports_the_simulator_side(path: Path) -> None:
    bad = _violations(_imports(path))
    assert not bad, f"{path.name} imports {bad}"


def test_the_check_catches_a_leak(tmp_path: Path) -> None:
    leaky = tmp_path / "leaky.py"
    leaky.write_text(
        "from uvs.diagrams.views import project\n"
        "def f():\n    from uvs.models.target_model import load_target_model\n"
        "import uvs.diagrams.metrics\n"
        "from uvs.models import model_path, target_model\n"
        "from uvs.models.target_appearance import load_target_appearance\n"
        "from .features import ImageFeatures\n"
    )
    assert _violations(_imports(leaky)) == ["uvs.diagrams.metrics", "uvs.diagrams.views", "uvs.models.target_model"]


def test_importing_every_servo_module_loads_no_simulator_module() -> None:
    modules = [f"uvs.systems.{p.stem}" for p in SERVO_MODULES if p.stem != "__init__"]
    code = (
        "import importlib, json, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('uvs.'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    loaded = json.loads(out.strip().splitlines()[-1])
    assert [m for m in loaded if m.startswith(FORBIDDEN_PREFIXES)] == []
    assert "uvs.systems.uncalibrated_servo" in loaded  # the check ran on the block too
