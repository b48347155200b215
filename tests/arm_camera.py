"""Ground truth for the servo systems' unit tests: an arm with a random camera seeing random points."""

from __future__ import annotations

import numpy as np

import synthetic as syn
from uvs.systems.features import ImageFeatures
from uvs.systems.robot_kinematics import RobotKinematics

Q0 = np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 189.0])


class ArmCamera:
    """Ground truth: the arm with a camera on a random mount seeing random points.

    The camera looks roughly along the tool's z axis (tilted up to 15 deg,
    random roll, 5-15 cm off the flange) with a random K; the points lie at
    0.6-1.2 m depth inside the image seen at Q0.
    """

    def __init__(self, kinematics: RobotKinematics, seed: int, num_points: int = 8) -> None:
        rng = np.random.default_rng(seed)
        self.kin = kinematics
        self.K = syn.random_K(rng, (400.0, 700.0))
        self.X_FC = syn.random_mount(rng)
        uv = rng.uniform([120.0, 90.0], [520.0, 390.0], size=(num_points, 2))
        z = rng.uniform(0.6, 1.2, size=num_points)
        p_C = np.linalg.solve(self.K, np.column_stack([uv, np.ones(num_points)]).T).T * z[:, None]
        self.p_W = self.pose_WC(Q0).transform(p_C)

    def pose_WC(self, q: np.ndarray) -> syn.Pose:
        X_WF = self.kin.tool_pose(q)
        return syn.Pose(X_WF.rotation().matrix(), X_WF.translation()) @ self.X_FC

    def y(self, q: np.ndarray) -> np.ndarray:
        px, z = syn.project(self.K, self.pose_WC(q), self.p_W)
        assert z.min() > 0.05, "a point went behind the camera"
        return px.reshape(-1)

    def J(self, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
        """True J_q by central differences of y(q)."""
        cols = []
        for i in range(q.shape[0]):
            e = np.zeros(q.shape[0])
            e[i] = h
            cols.append((self.y(q + e) - self.y(q - e)) / (2.0 * h))
        return np.column_stack(cols)

    def L(self, q: np.ndarray) -> np.ndarray:
        """True image Jacobian w.r.t. the tool's body twist (the arm is not singular here)."""
        return self.J(q) @ np.linalg.inv(self.kin.tool_jacobian(q))

    def features(self, q: np.ndarray, valid: np.ndarray | None = None) -> ImageFeatures:
        valid = np.ones(self.p_W.shape[0], bool) if valid is None else np.asarray(valid, bool)
        pts = self.y(q).reshape(-1, 2).copy()
        pts[~valid] = np.nan
        return ImageFeatures(points=pts, point_valid=valid)
