"""Test-session settings shared by every test module."""

from __future__ import annotations


def pytest_collection_modifyitems(session, config, items) -> None:
    """Slow tests first (their order kept), then the rest: pytest-xdist hands tests out
    in this order, so the few long rendered runs start at once on the workers and the
    many short tests fill in around them, instead of one long run starting last and
    leaving the other workers idle at the end."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
