"""The package imports as installed, with one `uvs` namespace."""

import importlib
import os
import shutil
import subprocess
import sys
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


def _pick_python(tmp_path: Path, uvs_python: str) -> subprocess.CompletedProcess:
    script = f'source "{REPO / "scripts" / "_setup.sh"}"; uvs_pick_python'
    return subprocess.run(["bash", "-c", script], capture_output=True, text=True,
                          env={**os.environ, "UVS_PYTHON": uvs_python}, cwd=tmp_path)


def test_a_uvs_python_that_does_not_run_is_refused_naming_it(tmp_path: Path) -> None:
    result = _pick_python(tmp_path, "python3.99-not-here")
    assert result.returncode != 0 and result.stdout == ""
    assert "UVS_PYTHON=python3.99-not-here does not run" in result.stderr


def test_a_uvs_python_older_than_3_11_is_refused_naming_it(tmp_path: Path) -> None:
    old = tmp_path / "python3.9"
    old.write_text('#!/bin/sh\ncase "$2" in *version_info*) exit 1;; *platform*) echo 3.9.18;; esac\nexit 0\n')
    old.chmod(0o755)
    result = _pick_python(tmp_path, str(old))
    assert result.returncode != 0 and result.stdout == ""
    assert f"UVS_PYTHON={old} is Python 3.9.18; drake needs 3.11 or newer" in result.stderr


def test_a_good_uvs_python_is_used(tmp_path: Path) -> None:
    result = _pick_python(tmp_path, sys.executable)
    assert result.returncode == 0 and result.stdout.strip() == sys.executable


def test_the_set_up_finds_the_installed_mesa_and_installs_nothing(tmp_path: Path) -> None:
    # This suite renders, so Mesa EGL is here; the check must say so without apt-get
    # (kept off PATH: a wrong "missing" would print how to install instead of installing).
    # A single ls of several candidate paths once failed whenever one was absent, so every
    # scripts/demo and scripts/test ran apt-get install libgl1-mesa-dri.
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("ldconfig", "grep", "id", "dirname"):
        found = shutil.which(tool) or shutil.which(tool, path="/sbin:/usr/sbin")
        assert found, tool
        (bin_dir / tool).symlink_to(found)
    script = f'source "{REPO / "scripts" / "_setup.sh"}"; uvs_check_egl'
    result = subprocess.run(["/bin/bash", "-c", script], capture_output=True, text=True,
                            env={"PATH": str(bin_dir), "HOME": str(tmp_path)}, cwd=tmp_path)
    assert result.returncode == 0 and result.stderr == "", result.stderr
