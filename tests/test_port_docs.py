"""Every system's docstring names its ports the Drake way, and the names are the declared ones.

Drake documents a system with a ``.. pydrake_system::`` block (``name``,
``input_ports``, ``output_ports``). An entry with a parenthesis (``plan_status
(ibuvs-c, ibuvs-r)``) is a port some configurations lack; ``a (or b)`` is a port
that is ``a`` or ``b`` depending on how the system was built; ``X_W<suffix>`` a family of
ports named by a constructor argument. Abstract ports declare
real model values, and a value of the wrong type is refused naming the port.
"""

from __future__ import annotations

import inspect
import textwrap

import numpy as np
import pytest
import yaml
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import LeafSystem

from uvs.diagrams.frame_pose_sensor import FramePoseSensor
from uvs.diagrams.ideal_feature_camera import IdealFeatureCamera
from uvs.diagrams.image_binning import ImageBinning
from uvs.diagrams.joint_velocity_integrator import JointVelocityIntegrator
from uvs.models.target_appearance import load_target_appearance
from uvs.systems import LEAF_SYSTEMS, FeatureDetector, FeatureVectorizer, UncalibratedServo, empty_features


def port_block(cls: type) -> dict:
    """The parsed ``.. pydrake_system::`` block of a class docstring."""
    doc = inspect.getdoc(cls) or ""
    assert ".. pydrake_system::" in doc, f"{cls.__name__} has no pydrake_system block"
    lines = doc.split(".. pydrake_system::", 1)[1].splitlines()[1:]
    block = []
    for line in lines:
        if line.strip() and not line.startswith(" "):
            break
        block.append(line)
    data = yaml.safe_load(textwrap.dedent("\n".join(block)))
    assert data["name"] == cls.__name__
    return data


def check_ports(system, block: dict) -> None:
    for kind, count, get in (
        ("input_ports", system.num_input_ports(), system.get_input_port),
        ("output_ports", system.num_output_ports(), system.get_output_port),
    ):
        declared = {get(i).get_name() for i in range(count)}
        documented, optional = set(), set()
        for entry in block.get(kind) or []:
            name, _, rest = str(entry).partition(" ")
            if rest.startswith("(or "):
                alternative = rest[len("(or "):].rstrip(")").strip()
                optional.update({name, alternative})
            elif rest:
                optional.add(name)
            else:
                documented.add(name)
        # ``X_W<suffix>``: a family of ports named by a constructor argument.
        prefixes = tuple(n.split("<", 1)[0] for n in optional if "<" in n)
        declared_fixed = {n for n in declared if not (prefixes and n.startswith(prefixes))}
        assert documented <= declared, f"{system.get_name()} {kind}: documented but missing {documented - declared}"
        assert declared_fixed <= documented | optional, (
            f"{system.get_name()} {kind}: declared but undocumented {declared_fixed - documented - optional}"
        )


def servo_blocks() -> list[UncalibratedServo]:
    taught = empty_features(8, 12)
    taught = type(taught)(
        points=np.random.default_rng(0).uniform(100, 300, (8, 2)), point_valid=np.ones(8, bool),
        segments=np.random.default_rng(1).uniform(100, 300, (12, 2, 2)), segment_valid=np.ones(12, bool),
        segment_direction=np.repeat(np.arange(6), 2), image_size=(640, 480),
    )
    return [UncalibratedServo(m, taught_features=taught) for m in ("ibuvs", "ibuvs-c", "ibuvs-r")]


def other_systems() -> list[LeafSystem]:
    plant = MultibodyPlant(0.0)
    plant.Finalize()
    return [
        FeatureDetector(load_target_appearance(), (64, 48)),
        FeatureVectorizer(4),
        IdealFeatureCamera(np.eye(3), np.zeros((4, 3)), np.zeros((2, 2, 3)), np.zeros(2, int), (64, 48)),
        ImageBinning(32, 24, 2),
        FramePoseSensor(plant, {"F": plant.world_frame()}),
        JointVelocityIntegrator(-np.ones(6), np.ones(6), np.ones(6), 0.05),
    ]


def all_systems() -> list:
    blocks = servo_blocks()
    leaves = [s for b in blocks for s in b.GetSystems() if isinstance(s, LeafSystem) and type(s).__module__.startswith("uvs.")]
    return blocks + leaves + other_systems()


SYSTEMS = all_systems()


def test_every_servo_leaf_system_is_covered() -> None:
    covered = {type(s) for s in SYSTEMS}
    assert set(LEAF_SYSTEMS) <= covered, set(LEAF_SYSTEMS) - covered


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: f"{type(s).__name__}:{s.get_name()}")
def test_the_docstring_names_the_declared_ports(system) -> None:
    check_ports(system, port_block(type(system)))


def test_the_check_catches_an_undocumented_port() -> None:
    class Leaky(LeafSystem):
        """A system.

        .. pydrake_system::

            name: Leaky
            input_ports:
            - u
            output_ports:
            - y
        """

        def __init__(self) -> None:
            super().__init__()
            self.DeclareVectorInputPort("u", 1)
            self.DeclareVectorInputPort("secret", 1)
            self.DeclareVectorOutputPort("y", 1, lambda c, o: None)

    with pytest.raises(AssertionError, match="undocumented"):
        check_ports(Leaky(), port_block(Leaky))


@pytest.mark.parametrize("system", [s for s in SYSTEMS if isinstance(s, LeafSystem)],
                         ids=lambda s: f"{type(s).__name__}:{s.get_name()}")
def test_abstract_ports_declare_real_model_values(system) -> None:
    for i in range(system.num_input_ports()):
        port = system.get_input_port(i)
        if port.get_data_type().name == "kAbstractValued":
            model = port.Allocate()
            assert type(model.get_value()) is not object, f"{port.get_name()} has no real model value"


def test_a_wrong_type_on_a_port_is_refused_naming_the_port() -> None:
    supervisor = servo_blocks()[1].GetSubsystemByName("supervisor")
    context = supervisor.CreateDefaultContext()
    with pytest.raises((RuntimeError, TypeError, ValueError), match="jacobian"):
        supervisor.GetInputPort("jacobian").FixValue(context, AbstractValue.Make(RigidTransform()))


def test_a_python_value_of_the_wrong_type_is_refused_naming_the_port_and_the_type() -> None:
    # Drake sees every Python object as one C++ type; the servo's ports check the Python type.
    from uvs.systems import ServoController

    controller = ServoController(6, 4, period_s=0.05)
    context = controller.CreateDefaultContext()
    controller.GetInputPort("features").FixValue(context, AbstractValue.Make({"points": [[1.0, 2.0]]}))
    controller.GetInputPort("reference_features").FixValue(context, np.zeros(8))
    with pytest.raises(TypeError, match=r"input port 'features' expects a uvs\.systems\.features\.ImageFeatures, got a "
                                        r"builtins\.dict"):
        controller.GetOutputPort("feature_error_rms_px").Eval(context)
