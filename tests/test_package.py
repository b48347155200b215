"""The package imports as installed, with one `uvs` namespace."""

import importlib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "module, folder",
    [("uvs", "scripts"), ("uvs.systems", "systems"), ("uvs.diagrams", "diagrams"), ("uvs.models", "models")],
)
def test_subpackage_is_served_from_its_top_level_folder(module: str, folder: str) -> None:
    mod = importlib.import_module(module)
    assert Path(mod.__file__).resolve().parent.name == folder


def test_no_sys_path_edits_in_the_code() -> None:
    # Spelled in pieces so that this file itself holds no edit for a grep to find.
    edits = tuple("sys.path." + verb for verb in ("insert", "append"))
    offenders = [
        str(p.relative_to(REPO))
        for folder in ("systems", "diagrams", "scripts", "tests", "models")
        for p in (REPO / folder).rglob("*.py")
        if any(edit in p.read_text() for edit in edits)
    ]
    assert offenders == []


def test_uvs_bench_runs_the_geometry_benchmark(capsys) -> None:
    from uvs.cli import main

    assert main(["bench", "geometry", "--repeats", "1", "--number", "1"]) == 0
    out = capsys.readouterr().out
    for name in ("estimate_homography", "plan_tool_trajectory", "TrajectoryGenerator reference_features"):
        assert name in out


def test_the_code_refers_to_no_file_outside_the_repository() -> None:
    # Spelled in pieces, as above. The facts a reader needs live in the docstrings.
    outside = ("DESIGN" + ".md", "../" + "shared", "/work/" + "shared")
    offenders = [
        str(p.relative_to(REPO))
        for folder in ("systems", "diagrams", "scripts", "tests", "models")
        for p in (REPO / folder).rglob("*")
        if p.is_file() and p.suffix in (".py", ".urdf", ".sdf", ".yaml", "")
        and any(ref in p.read_text(errors="ignore") for ref in outside)
    ]
    assert offenders == []


def test_the_root_package_exports_what_a_script_needs() -> None:
    import uvs

    for name in ("UncalibratedServo", "ServoConfig", "load_scenario", "run_servo_task", "build_servo_loop"):
        assert name in uvs.__all__ and getattr(uvs, name) is not None
    from uvs.systems import UncalibratedServo

    assert uvs.UncalibratedServo is UncalibratedServo
