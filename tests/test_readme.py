"""The README's code runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks(section: str) -> list[str]:
    text = README.read_text()
    start = text.index(f"## {section}")
    end = text.find("\n## ", start + 1)
    return re.findall(r"```python\n(.*?)```", text[start:end if end > 0 else None], flags=re.S)


def test_the_section_has_its_two_examples() -> None:
    assert len(python_blocks("Use the servo in your own Diagram")) == 2


def test_the_drake_way_unit_test_example_runs() -> None:
    exec(compile(python_blocks("Use the servo in your own Diagram")[1], "README.md", "exec"), {})


@pytest.mark.slow
def test_the_users_own_diagram_example_servos_to_the_taught_pose() -> None:
    scope: dict = {}
    exec(compile(python_blocks("Use the servo in your own Diagram")[0], "README.md", "exec"), scope)
    status = scope["status"]
    assert status.done, status.failure
    # Ground truth from the user's plant: the tool is at the goal.
    from uvs.diagrams.arm_kinematics import pose_error
    import numpy as np

    plant, tool, context = scope["plant"], scope["tool"], scope["context"]
    err_m, err_rad = pose_error(scope["X_WF_goal"], tool.CalcPoseInWorld(plant.GetMyContextFromRoot(context)))
    # One taught image in Drake's default scene (no supersampling, aliased edges): measured
    # 0.49 mm / 0.027 deg (1.7 mm while REFINE also chased where the edges end). That is the
    # detector's limit there: its error left by one image (marks 0.04 px, edges 0.02 px across)
    # gives 0.5-0.6 mm median, 1.1-1.2 mm at p95, through this scene's weakest pose directions
    # (0.04 px of image change per mm); our station's supersampled images reach 0.1 mm.
    assert err_m <= 1.2e-3 and np.degrees(err_rad) <= 0.06, (err_m, np.degrees(err_rad))
