"""The sweep SPEC: validation naming the field, and the draws it describes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from uvs.diagrams.config_io import ConfigError
from uvs.diagrams.scenario import load_scenario, scenario_from_mapping
from uvs.diagrams.sweep_spec import load_spec, spec_from_mapping, study_cases
from uvs.diagrams.views import check_views

DRAWN = {
    "methods": ["ibuvs", "ibuvs-r"],
    "base": "case1",
    "samples": 6,
    "seed": 11,
    "vary": {
        "start_rotation": {"axis": "optical", "angle_deg": {"uniform": [-170, 170]}, "tilt_deg": {"uniform": [0, 25]}},
        "start_translation": {"length_m": {"uniform": [0.0, 0.3]}},
        "camera": {"focal_px": {"uniform": [240, 340]}, "aspect": {"uniform": [0.97, 1.03]},
                   "principal_offset_px": {"uniform": [-15, 15]}},
        "hand_eye": {"offset_m": {"uniform": [-0.03, 0.03]}, "rotation_deg": {"uniform": [-10, 10]}},
    },
}


@pytest.mark.parametrize(
    "change, field",
    [
        ({"methods": ["ibuvs", "ibvs"]}, "methods[1]"),
        ({"methods": []}, "methods"),
        ({"samples": 0}, "samples"),
        ({"samples": "many"}, "samples"),
        ({"seed": -1}, "seed"),
        ({"admissible_only": "yes"}, "admissible_only"),
        ({"colour": "red"}, "colour"),
        ({"base": "no_such_scenario"}, "base"),
        ({"vary": {"start_rotation": {"angle_deg": {"uniform": [10, 5]}}}}, "vary.start_rotation.angle_deg.uniform"),
        ({"vary": {"start_rotation": {"angle": 3}}}, "vary.start_rotation.angle"),
        ({"vary": {"start_rotation": {"axis": "sideways"}}}, "vary.start_rotation.axis"),
        ({"vary": {"camera": {"focal_px": {"gamma": [1, 2]}}}}, "vary.camera.focal_px"),
        ({"vary": {"camera": {"focal_px": {"uniform": [-10, 300]}}}}, "vary.camera.focal_px"),
        ({"vary": {"camera": {"focal_px": [300, "wide"]}}}, "vary.camera.focal_px[1]"),
        ({"vary": {"feature_noise_px": {"uniform": [-1, 1]}}}, "vary.feature_noise_px"),
        ({"vary": {"lighting": 3}}, "vary.lighting"),
        ({"vary": {"start_translation": {"length_m": {"normal": [0.1, -1]}}}}, "vary.start_translation.length_m.normal"),
        ({"scenarios": ["case1"]}, "base"),
    ],
)
def test_bad_specs_are_refused_naming_the_field(change, field):
    data = dict(DRAWN, **change)
    with pytest.raises(ConfigError) as err:
        spec_from_mapping(data)
    assert str(err.value).startswith(field), str(err.value)


def test_a_spec_file_that_is_a_folder_or_missing_or_not_yaml_is_named(tmp_path):
    with pytest.raises(ConfigError, match="is a folder"):
        load_spec(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_spec(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("methods: [ibuvs\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_spec(bad)


def test_draws_follow_the_description_and_are_admissible():
    """Each drawn start: rotation angle within the range about the drawn camera's
    optical axis (up to the tilt), translation within 0.3 m, f within [240, 340];
    every case admissible (its views hold every mark); the same seed, the same
    study; another seed, another one."""
    spec = spec_from_mapping(DRAWN)
    cases, redraws = study_cases(spec)
    assert len(cases) == 6 and redraws >= 0
    for case in cases:
        scenario = scenario_from_mapping(case.scenario, name=case.name)
        check_views(scenario)  # raises if a mark is missed
        assert case.refused is None
        p = case.params
        assert 240 <= p["focal_px"] <= 340 and 0 <= p["rotation_tilt_deg"] <= 25
        fx, fy = scenario.camera.focal_px
        assert fx == pytest.approx(p["focal_px"], abs=1e-3) and fy / fx == pytest.approx(p["aspect"], abs=1e-4)
        R = Rotation.from_rotvec(np.radians(scenario.initial_offset.rotvec_deg))
        axis = scenario.X_FC().rotation().matrix()[:, 2]
        turned = R.inv() * Rotation.from_rotvec(np.radians(p["rotation_angle_deg"]) * axis)
        assert np.degrees(turned.magnitude()) == pytest.approx(p["rotation_tilt_deg"], abs=1e-3)
        assert np.linalg.norm(scenario.initial_offset.xyz_mm) / 1000 == pytest.approx(p["translation_length_m"], abs=1e-5)
        assert np.linalg.norm(scenario.initial_offset.xyz_mm) <= 300.0 + 1e-6
    again, _ = study_cases(spec)
    assert [c.scenario for c in again] == [c.scenario for c in cases]
    other, _ = study_cases(spec_from_mapping(dict(DRAWN, seed=12)))
    assert [c.scenario for c in other] != [c.scenario for c in cases]


def test_a_grid_runs_every_draw_at_each_value_on_the_same_start():
    spec = spec_from_mapping(dict(DRAWN, samples=2, vary=dict(DRAWN["vary"], feature_noise_px=[0.0, 0.5])))
    cases, _ = study_cases(spec)
    assert [c.name for c in cases] == ["sweep_0000_g0", "sweep_0000_g1", "sweep_0001_g0", "sweep_0001_g1"]
    for a, b in (cases[0:2], cases[2:4]):
        assert a.scenario["feature_noise_px"] == 0.0 and b.scenario["feature_noise_px"] == 0.5
        assert a.scenario["initial_offset"] == b.scenario["initial_offset"]
        assert a.scenario["camera"] == b.scenario["camera"] and a.scenario["seed"] == b.scenario["seed"]


def test_without_admissible_only_an_inadmissible_draw_is_a_refused_case():
    # Tilting the camera 40-80 deg about a random axis turns the target out of view often.
    data = dict(DRAWN, samples=12, admissible_only=False,
                vary={"start_rotation": {"axis": "random", "angle_deg": {"uniform": [40, 80]}}})
    cases, redraws = study_cases(spec_from_mapping(data))
    assert redraws == 0 and len(cases) == 12
    refused = [c for c in cases if c.refused]
    assert refused and all("out of view" in c.refused for c in refused)
    with pytest.raises(ConfigError, match="not admissible after 3 redraws"):
        study_cases(spec_from_mapping(dict(data, admissible_only=True, max_redraws=3,
                                           vary={"start_translation": {"length_m": 1.5, "direction": [1, 0, 0]}})))


def test_listed_scenarios_resolve_relative_to_the_spec_with_globs(tmp_path):
    starts = tmp_path / "starts"
    starts.mkdir()
    for i, angle in enumerate((10.0, 20.0)):
        (starts / f"s{i}.yaml").write_text(yaml.safe_dump({"initial_offset": {"rotvec_deg": [0.0, 0.0, angle]}}))
    spec_file = tmp_path / "study.yaml"
    spec_file.write_text(yaml.safe_dump({"methods": ["ibuvs-c"], "scenarios": ["starts/*.yaml", "case2"]}))
    spec = load_spec(spec_file)
    assert spec.name == "study" and len(spec.scenarios) == 3
    cases, _ = study_cases(spec)
    assert [c.scenario["initial_offset"]["rotvec_deg"][2] for c in cases[:2]] == [10.0, 20.0]
    assert cases[2].scenario["initial_offset"] == load_scenario("case2").to_mapping()["initial_offset"]
    spec_file.write_text(yaml.safe_dump({"scenarios": ["missing/*.yaml"]}))
    with pytest.raises(ConfigError, match=r"scenarios\[0\]: 'missing/\*.yaml' matches no file"):
        load_spec(spec_file)


MARKS = [f"dot_{i}" for i in range(8)]
FAULTS = [
    {"kind": "outlier", "features": {"choose": 2, "from": MARKS}, "offset_px": {"uniform": [10, 50]},
     "phase": "track", "after_s": {"uniform": [0.5, 3.0]}, "duration_s": 2.0},
    {"kind": "push", "joint_offsets_deg": [2, 4], "phase": "track", "after_s": 2.0},
]


@pytest.mark.parametrize(
    "fault, field",
    [
        ({"features": ["dot_1"]}, "vary.faults[0].kind"),
        ({"kind": "smash"}, "vary.faults[0].kind"),
        ({"kind": "occlude", "features": ["dot_1"], "colour": "red"}, "vary.faults[0].colour"),
        ({"kind": "occlude", "features": {"choose": 9, "from": MARKS}}, "vary.faults[0].features.choose"),
        ({"kind": "occlude", "features": {"pick": 1, "from": MARKS}}, "vary.faults[0].features"),
        ({"kind": "occlude", "features": ["P3"]}, "vary.faults[0].features"),
        ({"kind": "outlier", "features": ["dot_1"]}, "vary.faults[0].offset_px"),
        ({"kind": "outlier", "features": ["dot_1"], "offset_px": {"uniform": [-5, 5]}}, "vary.faults[0].offset_px"),
        ({"kind": "push"}, "vary.faults[0].joint_offsets_deg"),
        ({"kind": "freeze_frames", "duration_s": 0}, "vary.faults[0].duration_s"),
        ({"kind": "freeze_frames", "phase": "lunch"}, "vary.faults[0].phase"),
        ({"kind": "freeze_frames", "after_s": {"uniform": [0, "late"]}}, "vary.faults[0].after_s.uniform[1]"),
    ],
)
def test_bad_fault_templates_are_refused_naming_the_field(fault, field):
    with pytest.raises(ConfigError) as err:
        spec_from_mapping(dict(DRAWN, vary={"faults": [fault]}))
    assert str(err.value).startswith(field), str(err.value)


def test_a_fault_template_naming_a_mark_the_target_lacks_is_refused():
    spec = spec_from_mapping(dict(DRAWN, vary={"faults": [{"kind": "occlude", "features": ["dot_12"]}]}))
    with pytest.raises(ConfigError, match=r"^vary.faults\[0\].features: the target of case1 has no mark dot_12"):
        study_cases(spec)


def test_drawn_faults_follow_their_templates():
    """Each draw gets both faults: two distinct marks of the list, an offset of 10-50 px in
    some direction, a push of 2 or 4 deg (a grid: every start at both) over all 6 joints."""
    spec = spec_from_mapping(dict(DRAWN, samples=5, vary=dict(DRAWN["vary"], faults=FAULTS)))
    cases, _ = study_cases(spec)
    assert len(cases) == 10
    directions, chosen = [], set()
    for case in cases:
        scenario = scenario_from_mapping(case.scenario, name=case.name)  # a valid scenario
        outlier, push = scenario.faults
        assert outlier.kind == "outlier" and push.kind == "push"
        assert len(set(outlier.features)) == 2 and set(outlier.features) <= set(MARKS)
        chosen.add(outlier.features)
        assert case.params["fault0_features"] == " ".join(outlier.features)
        size = np.hypot(*outlier.offset_px)
        assert 10 - 1e-2 <= size <= 50 + 1e-2 and size == pytest.approx(case.params["fault0_offset_px"], abs=1e-2)
        directions.append(np.arctan2(outlier.offset_px[1], outlier.offset_px[0]))
        assert 0.5 <= outlier.after_s <= 3.0 and outlier.duration_s == 2.0 and outlier.phase == "track"
        assert len(push.joint_offsets_deg) == 6
        assert np.linalg.norm(push.joint_offsets_deg) == pytest.approx(case.params["fault1_joint_offsets_deg"], abs=1e-3)
        assert push.after_s == 2.0 and push.duration_s is None
    sizes = [c.params["fault1_joint_offsets_deg"] for c in cases]
    assert sizes == [2.0, 4.0] * 5
    for a, b in zip(cases[0::2], cases[1::2]):  # the grid's two values share the start and the outlier
        assert a.scenario["initial_offset"] == b.scenario["initial_offset"]
        assert a.scenario["faults"][0] == b.scenario["faults"][0]
    assert len(chosen) > 1 and np.ptp(directions) > 1.0  # drawn, not fixed


@pytest.mark.parametrize("path", sorted((Path(__file__).parent.parent / "models" / "studies").glob("*.yaml")),
                         ids=lambda p: p.name)
def test_the_published_studies_load(path: Path) -> None:
    """Every study the README quotes is a valid SPEC (its errors would name the field)."""
    spec = load_spec(path)
    assert spec.methods and spec.name == path.stem
