"""An ideal, kinematic stand-in for the simulation, for tests of servo logic.

Features are the exact projections of the scenario's target (ground truth, from
tests/ground_truth.py: the pinhole model written in test code, not the
simulator's ``uvs.diagrams.views``) from the camera pose the arm's forward
kinematics give; joints follow the command
exactly (q += qdot dt). No rendering, no dynamics: fast, and every quantity
has a closed-form truth to compare with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform

from uvs.diagrams.scenario import Scenario, load_scenario
from uvs.diagrams.simulation import build_simulation
from uvs.models.target_model import load_target_model
from uvs.systems.features import ImageFeatures
from uvs.systems.robot_kinematics import RobotKinematics

import ground_truth as gt


@dataclass
class KinematicWorld:
    scenario: Scenario
    kinematics: RobotKinematics
    start_q: np.ndarray
    desired_q: np.ndarray

    @classmethod
    def of(cls, name: str = "case2") -> "KinematicWorld":
        """The world of a scenario, with its start and desired joint positions (by IK)."""
        scenario = load_scenario(name)
        sim = build_simulation(scenario)
        return cls(scenario, RobotKinematics(), sim.start_positions(), sim.desired_positions())

    def __post_init__(self) -> None:
        self.target = load_target_model(self.scenario.target.model)
        self.K = self.scenario.camera.intrinsics()
        self.X_FC = self.scenario.X_FC()
        self.X_WT = self.scenario.X_WT()
        self.size = (self.scenario.camera.width, self.scenario.camera.height)

    def X_WC(self, q: np.ndarray) -> RigidTransform:
        return self.kinematics.tool_pose(q) @ self.X_FC

    def features(self, q: np.ndarray, margin_px: float = 8.0) -> ImageFeatures:
        """True projections; a point closer than ``margin_px`` to the border is invalid."""
        f = gt.target_features(self.K, self.X_WC(q), self.X_WT, self.target, self.size)
        w, h = self.size
        p = f.points
        inside = (p[:, 0] > margin_px) & (p[:, 0] < w - margin_px) & (p[:, 1] > margin_px) & (p[:, 1] < h - margin_px)
        return ImageFeatures(
            points=np.where(inside[:, None], p, np.nan),
            point_valid=inside,
            segments=f.segments,
            segment_valid=f.segment_valid,
            segment_direction=f.segment_direction,
            image_size=self.size,
        )

    def image_jacobian(self, q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
        """True d(points)/dq by central differences (2N x n)."""
        cols = []
        for i in range(len(q)):
            dq = np.zeros(len(q))
            dq[i] = eps
            cols.append(
                (gt.target_features(self.K, self.X_WC(q + dq), self.X_WT, self.target, self.size).points
                 - gt.target_features(self.K, self.X_WC(q - dq), self.X_WT, self.target, self.size).points
                 ).reshape(-1) / (2 * eps)
            )
        return np.column_stack(cols)

    def true_hand_eye_term(self, X_WC1: RigidTransform) -> np.ndarray:
        """x_i = K R_CF p_FCo / z1_i , z1_i the depth of plane mark i at the desired pose."""
        plane_W, _ = gt.target_points_W(self.target, self.X_WT)
        _, z1 = gt.project(self.K, X_WC1, plane_W)
        R_CF = self.X_FC.rotation().inverse().matrix()
        return np.outer(1.0 / z1, self.K @ R_CF @ self.X_FC.translation())
