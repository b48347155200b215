"""Scenario configs and the Drake Diagrams built from them."""
