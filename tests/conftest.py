"""Test-session settings shared by every test module."""

from __future__ import annotations


def pytest_collection_modifyitems(session, config, items) -> None:
    """Slow tests first (their order kept), then the rest: with pytest-xdist's work
    stealing (``scripts/test`` runs ``--dist worksteal``) the long rendered runs start
    early and spread over the workers as they steal, and the many short tests fill in
    around them, instead of one long run starting last and leaving a worker idle. (With
    the default ``--dist load`` the first worker's opening chunk would take every slow
    test in a row.)"""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _joint_speeds_within_limits(monkeypatch):
    """Every in-process servo run of the suite, whatever the test: the commanded joint
    speeds never exceed the arm's limits, and neither do the measured ones (logged at the
    control ticks; test_simulation.py checks the plant every 1 ms), on the
    kinematic arm and on the MultibodyPlant (whose desired trajectory is ramped, within
    its acceleration limit and 97 % of the speed limits, with its acceleration fed
    forward: before that, the PD tracking drove a classical IBUVS failure to 1.44x)."""
    from uvs.diagrams import runner

    read_log = runner._read_log

    def checked(loop, context):
        log = read_log(loop, context)
        v_limit = loop.simulation.plant.GetVelocityUpperLimits()
        command = log.command[np.isfinite(log.command).all(axis=1)]
        assert np.all(np.abs(command) <= v_limit * (1 + 1e-9)), "a commanded joint speed exceeds its limit"
        assert np.all(np.abs(log.v) <= v_limit * (1 + 1e-9)), "a measured joint speed exceeds its limit"
        return log

    monkeypatch.setattr(runner, "_read_log", checked)
