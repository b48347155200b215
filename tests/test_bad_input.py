"""Bad input gets a clear error naming the field, file or flag, never a traceback, and
before any simulation; an interrupted run still writes what it measured."""

from __future__ import annotations

import json
import time

import pytest

from uvs.cli import main
from uvs.diagrams.config_io import ConfigError
from uvs.diagrams.scenario import load_scenario


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "is empty"),
        ("# only a comment\n", "is empty"),
        ("camera:\n", "camera: expected a mapping of CameraConfig keys, got null"),
        ("seed: 1\nseed: 2\n", "seed: given twice (lines 1 and 2)"),
        ("camera:\n  width: 640\n  width: 320\n", "width: given twice"),
        ("servo:\n  supervisor:\n    time_limit_s: .inf\n", "servo.supervisor.time_limit_s: must be positive and finite"),
        ("- 1\n- 2\n", "expected a mapping of scenario keys, got list"),
    ],
)
def test_scenario_files_that_would_be_silently_misread_are_refused(tmp_path, text, message):
    path = tmp_path / "s.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert message in str(err.value) and (str(path) in str(err.value) or message.split(":")[0] in str(err.value))


def test_a_folder_a_binary_file_and_a_target_that_is_not_xml_are_named(tmp_path):
    with pytest.raises(ConfigError, match="is a folder"):
        load_scenario(tmp_path)
    binary = tmp_path / "b.yaml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    with pytest.raises(ConfigError, match=f"{binary}: not a text"):
        load_scenario(binary)
    bad_target = tmp_path / "target.sdf"
    bad_target.write_text("this is not xml <")
    scenario = tmp_path / "t.yaml"
    scenario.write_text(f"target:\n  model: {bad_target}\n")
    with pytest.raises(ConfigError, match=r"target.model: .*not a target SDF \(XML\)"):
        load_scenario(scenario)


def test_uvs_run_refuses_a_bad_out_or_json_before_simulating(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    t0 = time.perf_counter()
    assert main(["run", "--scenario", "case1", "--method", "ibuvs", "--camera", "ideal", "--arm", "kinematic",
                 "--out", str(a_file)]) == 2
    assert main(["run", "--scenario", "case1", "--method", "ibuvs", "--camera", "ideal", "--arm", "kinematic",
                 "--json", str(tmp_path)]) == 2
    assert time.perf_counter() - t0 < 5.0  # no run happened
    err = capsys.readouterr().err
    assert f"--out {a_file}: exists and is not a folder" in err
    assert f"--json {tmp_path}: is a folder" in err and "Traceback" not in err


def test_an_interrupted_run_still_writes_what_it_measured(tmp_path):
    from uvs.diagrams.runner import run_servo_task
    from uvs.run import save_run

    scenario = load_scenario("case1")
    calls = []

    def ctrl_c_after_two_seconds(line: str) -> None:
        calls.append(line)
        if len(calls) == 2:
            raise KeyboardInterrupt

    result = run_servo_task(scenario, "ibuvs-c", camera="ideal", arm="kinematic", progress=ctrl_c_after_two_seconds)
    r = result.report
    assert r["interrupted"] and not r["converged"] and r["failure"].startswith("interrupted (Ctrl-C) at t = 2.0")
    assert 1.9 <= r["sim_time_s"] <= 2.1 and len(result.log.t) >= 35
    save_run(result, scenario, tmp_path / "out", None)
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["interrupted"] and (tmp_path / "out" / "log.npz").exists()
