"""Ground truth for the vision-geometry tests: synthetic cameras, targets and
true image trajectories, built from poses and the pinhole model only (no code
under test is used here).

Frames (monogram notation): W world (= target frame; the plane of marks is
z = 0), C camera, F tool. A pose is a ``Pose(R, p)`` = X_AB with R_AB and
p_ABo. Pixels come from ``K p_C / z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

IMAGE_SIZE = (640, 480)


@dataclass(frozen=True)
class Pose:
    """X_AB: orientation R_AB and position p_ABo of frame B in frame A."""

    R: np.ndarray
    p: np.ndarray

    def __matmul__(self, other: Pose) -> Pose:
        return Pose(self.R @ other.R, self.p + self.R @ other.p)

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.p)

    def transform(self, p_B: np.ndarray) -> np.ndarray:
        """(N, 3) points measured in B -> measured in A."""
        return p_B @ self.R.T + self.p


def rot(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix exp([w]x) (Rodrigues)."""
    w = np.asarray(rotvec, dtype=float)
    theta = float(np.linalg.norm(w))
    if theta < 1e-300:
        return np.eye(3)
    k = w / theta
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * Kx + (1.0 - np.cos(theta)) * (Kx @ Kx)


def angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


def geodesic(X_W0: Pose, X_W1: Pose, s: float) -> Pose:
    """Straight line of the origin and constant-axis rotation from 0 to 1."""
    return geodesic_path(X_W0, X_W1, np.array([s]))[0]


def geodesic_path(X_W0: Pose, X_W1: Pose, s: np.ndarray) -> list[Pose]:
    """``geodesic`` at every s (the rotation's log is taken once)."""
    w = Rotation.from_matrix(X_W0.R.T @ X_W1.R).as_rotvec()
    return [Pose(X_W0.R @ rot(float(si) * w), (1 - si) * X_W0.p + si * X_W1.p) for si in s]


def random_K(rng: np.random.Generator, f_range: tuple[float, float] = (300.0, 900.0)) -> np.ndarray:
    """Intrinsics with skew, 640x480-class principal point."""
    fx = rng.uniform(*f_range)
    fy = fx * rng.uniform(0.9, 1.1)
    skew = rng.uniform(-0.05, 0.05) * fx
    cx = IMAGE_SIZE[0] / 2 + rng.uniform(-25, 25)
    cy = IMAGE_SIZE[1] / 2 + rng.uniform(-25, 25)
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def random_mount(rng: np.random.Generator) -> Pose:
    """A camera mount X_FC looking roughly along the tool's z axis: tilted up to 15 deg,
    random roll, 5-15 cm off the flange."""
    tilt = rng.normal(size=3)
    tilt[2] = 0.0
    tilt *= np.radians(15.0) * rng.uniform() / np.linalg.norm(tilt)
    R_FC = rot(tilt) @ rot([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    d = rng.normal(size=3)
    return Pose(R_FC, d / np.linalg.norm(d) * rng.uniform(0.05, 0.15))


def project(K: np.ndarray, X_WC: Pose, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths (N,) of world points seen from camera C."""
    p_C = X_WC.inverse().transform(p_W)
    z = p_C[:, 2]
    uvw = p_C @ K.T
    return uvw[:, :2] / uvw[:, 2:3], z


def look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> Pose:
    """Camera at ``eye`` with its z axis towards ``target``, rolled about it."""
    z = target - eye
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z]) @ rot([0.0, 0.0, roll])
    return Pose(R, np.asarray(eye, dtype=float))


# Six well-spread rig directions (box axes and three face diagonals), no three
# coplanar.
_RIG_DIRECTIONS = np.array(
    [
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [1.0, 1.0, 1.0],
        [1.0, -1.0, 0.6],
        [-0.7, 1.0, -1.0],
    ]
)


@dataclass(frozen=True)
class Scene:
    """Camera, hand-eye transform and target.

    Attributes:
        K: (3, 3) intrinsics.
        X_FC: camera pose in the tool frame.
        plane_W: (N, 3) coplanar marks (z = 0).
        directions_W: (D, 3) unit rig directions.
        segments_W: (M, 2, 3) rig edges, segment j parallel to
            directions_W[segment_direction[j]].
        segment_direction: (M,) direction index of each edge.
    """

    K: np.ndarray
    X_FC: Pose
    plane_W: np.ndarray
    directions_W: np.ndarray
    segments_W: np.ndarray
    segment_direction: np.ndarray

    @property
    def X_CF(self) -> Pose:
        return self.X_FC.inverse()


def random_scene(
    rng: np.random.Generator,
    num_points: int = 8,
    segments_per_direction: int = 3,
    num_directions: int = 6,
    size: float = 0.1,
    edge_length: tuple[float, float] = (0.08, 0.15),
    f_range: tuple[float, float] = (300.0, 900.0),
) -> Scene:
    """Random K, hand-eye X_FC, ``num_points`` marks in the square
    [-size, size]^2 of z = 0, and a rig of ``num_directions`` directions with
    ``segments_per_direction`` edges each (lengths in ``edge_length``) inside
    [-1.2 size, 1.2 size]^2 x [0, size]."""
    K = random_K(rng, f_range)
    R_FC = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    u = rng.normal(size=3)
    p_FC = u / np.linalg.norm(u) * rng.uniform(0.05, 0.2)
    xy = rng.uniform(-size, size, size=(num_points, 2))
    plane = np.column_stack([xy, np.zeros(num_points)])
    R_rig = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    dirs = _RIG_DIRECTIONS[:num_directions] @ R_rig.T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    segs, seg_dir = [], []
    for d, v in enumerate(dirs):
        for _ in range(segments_per_direction):
            centre = rng.uniform([-1.2 * size, -1.2 * size, 0.0], [1.2 * size, 1.2 * size, size])
            half = 0.5 * rng.uniform(*edge_length) * v
            segs.append([centre - half, centre + half])
            seg_dir.append(d)
    return Scene(K, Pose(R_FC, p_FC), plane, dirs, np.array(segs), np.array(seg_dir))


@dataclass(frozen=True)
class View:
    """What one camera pose sees (noise-free unless noise was added)."""

    points: np.ndarray  # (N, 2)
    depth: np.ndarray  # (N,)
    segments: np.ndarray  # (M, 2, 2)
    vanishing: np.ndarray  # (D, 3) true homogeneous vanishing points K R_CW d


def view(scene: Scene, X_WC: Pose, sigma: float = 0.0, rng: np.random.Generator | None = None) -> View:
    pts, z = project(scene.K, X_WC, scene.plane_W)
    ends, _ = project(scene.K, X_WC, scene.segments_W.reshape(-1, 3))
    segs = ends.reshape(-1, 2, 2)
    if sigma > 0:
        pts = pts + rng.normal(scale=sigma, size=pts.shape)
        segs = segs + rng.normal(scale=sigma, size=segs.shape)
    van = scene.directions_W @ X_WC.R @ scene.K.T  # rows K R_CW d
    van /= np.linalg.norm(van, axis=1, keepdims=True)
    return View(pts, z, segs, van)


def true_camera_trajectory(scene: Scene, X_WC0: Pose, X_WC1: Pose, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S, N, 2) pixels and (S, N) depths along the straight-line + geodesic
    motion of the camera frame from C0 to C1."""
    out = [project(scene.K, X, scene.plane_W) for X in geodesic_path(X_WC0, X_WC1, s)]
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


def true_tool_trajectory(scene: Scene, X_WF0: Pose, X_WF1: Pose, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S, N, 2) pixels and (S, N) depths along the straight-line + geodesic
    motion of the tool frame, camera attached: C(s) = F(s) X_FC."""
    out = [project(scene.K, X @ scene.X_FC, scene.plane_W) for X in geodesic_path(X_WF0, X_WF1, s)]
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


def true_hand_eye_term(scene: Scene, X_WC1: Pose) -> np.ndarray:
    """(N, 3) x_i = K R_CF p_FCo / z1_i (z1_i: depth of mark i at the desired pose)."""
    _, z1 = project(scene.K, X_WC1, scene.plane_W)
    T = scene.K @ scene.X_CF.R @ scene.X_FC.p
    return T[None, :] / z1[:, None]


def calibration_poses(X_WF0: Pose, scene: Scene, axes_F: np.ndarray, angle_deg_: float) -> list[Pose]:
    """Camera poses after pure tool rotations about the tool origin (one per
    row of ``axes_F``, axes measured in F0)."""
    out = []
    for a in np.atleast_2d(axes_F):
        a = a / np.linalg.norm(a)
        out.append(X_WF0 @ Pose(rot(np.radians(angle_deg_) * a), np.zeros(3)) @ scene.X_FC)
    return out


def random_camera_pose(rng: np.random.Generator, distance=(0.6, 1.2), cone_deg=50.0, tilt_deg=8.0) -> Pose:
    """A camera roughly looking at the target centre from the +z side."""
    while True:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        if d[2] > np.cos(np.radians(cone_deg)):
            break
    eye = d * rng.uniform(*distance)
    X = look_at(eye, rng.uniform(-0.03, 0.03, size=3), rng.uniform(-np.pi, np.pi))
    tilt = rng.normal(size=3)
    tilt *= np.radians(tilt_deg) * rng.uniform() / np.linalg.norm(tilt)
    return Pose(X.R @ rot(tilt), X.p)


@dataclass(frozen=True)
class Case:
    """One start/desired pair: camera poses, tool poses and what is seen."""

    scene: Scene
    X_WC0: Pose
    X_WC1: Pose

    @property
    def X_WF0(self) -> Pose:
        return self.X_WC0 @ self.scene.X_CF

    @property
    def X_WF1(self) -> Pose:
        return self.X_WC1 @ self.scene.X_CF

    @property
    def angle_deg(self) -> float:
        return angle_deg(self.X_WC0.R.T @ self.X_WC1.R)


def _in_image(p: np.ndarray, margin: float = 5.0) -> bool:
    w, h = IMAGE_SIZE
    return bool(np.all((p[..., 0] > margin) & (p[..., 0] < w - margin) & (p[..., 1] > margin) & (p[..., 1] < h - margin)))


def random_case(
    rng: np.random.Generator,
    max_angle_deg: float = 170.0,
    min_angle_deg: float = 0.0,
    visible: bool = False,
    min_depth: float = 0.1,
    **scene_kwargs,
) -> Case:
    """Random scene and start/desired camera poses with the target in front of
    the camera at both ends and along both the camera-frame and the
    tool-frame true paths; ``visible`` also keeps every mark and rig end point
    inside the 640x480 image at both ends."""
    s = np.linspace(0.0, 1.0, 41)
    while True:
        scene = random_scene(rng, **scene_kwargs)
        X_WC1 = random_camera_pose(rng)
        X_WC0 = random_camera_pose(rng)
        case = Case(scene, X_WC0, X_WC1)
        if not (min_angle_deg <= case.angle_deg <= max_angle_deg):
            continue
        _, zc = true_camera_trajectory(scene, X_WC0, X_WC1, s)
        _, zt = true_tool_trajectory(scene, case.X_WF0, case.X_WF1, s)
        if zc.min() < min_depth or zt.min() < min_depth:
            continue
        if visible:
            v0, v1 = view(scene, X_WC0), view(scene, X_WC1)
            if not all(_in_image(a) for a in (v0.points, v1.points, v0.segments, v1.segments)):
                continue
            ends = scene.segments_W.reshape(-1, 3)
            if min(project(scene.K, X, ends)[1].min() for X in (X_WC0, X_WC1)) < min_depth:
                continue
        return case


def random_large_rotation_case(rng: np.random.Generator, angle_deg_: float, min_depth: float = 0.1) -> Case:
    """A case whose camera rotation is exactly ``angle_deg_``, about an axis
    near the optical axis (the only way to keep the target in front for
    rotations near 180 deg)."""
    s = np.linspace(0.0, 1.0, 41)
    while True:
        scene = random_scene(rng)
        X_WC1 = random_camera_pose(rng)
        axis = np.array([0.0, 0.0, 1.0]) + rng.normal(scale=0.15, size=3)
        axis /= np.linalg.norm(axis)
        R_C1C0 = rot(np.radians(angle_deg_) * axis)
        p_C1C0 = rng.normal(scale=0.15, size=3)
        X_WC0 = X_WC1 @ Pose(R_C1C0, p_C1C0)
        case = Case(scene, X_WC0, X_WC1)
        _, zc = true_camera_trajectory(scene, X_WC0, X_WC1, s)
        _, zt = true_tool_trajectory(scene, case.X_WF0, case.X_WF1, s)
        if zc.min() >= min_depth and zt.min() >= min_depth:
            return case


# --------------------------------------------------------------------------
# The noise experiment. Ground truth comes from the functions above; the
# estimates go through uvs.systems.vision_geometry (the code under test).


@dataclass(frozen=True)
class NoiseResult:
    """Per-trial plan errors (max over s and points, px) of both frames; NaN
    where the noisy estimate was refused with ValueError."""

    camera_px: np.ndarray
    tool_px: np.ndarray
    hand_eye_rel: np.ndarray
    angles_deg: np.ndarray
    failures: list[str]

    def summary(self) -> dict[str, float]:
        out: dict[str, float] = {"trials": float(self.camera_px.size)}
        for name, e in (("camera", self.camera_px), ("tool", self.tool_px)):
            ok = e[np.isfinite(e)]
            out[f"{name}_median_px"] = float(np.median(ok))
            out[f"{name}_p95_px"] = float(np.percentile(ok, 95))
            out[f"{name}_refused"] = float(np.sum(~np.isfinite(e)))
        ok = self.hand_eye_rel[np.isfinite(self.hand_eye_rel)]
        out["hand_eye_rel_median"] = float(np.median(ok))
        return out


#: The rig of the noise experiment: 6 directions, 4 edges of 0.2-0.3 m each
#: (a 0.1 m half-width plane of 8 marks), cameras at 0.6-1.2 m, f 300-900 px.
NOISE_SCENE = dict(num_points=8, segments_per_direction=4, num_directions=6, edge_length=(0.2, 0.3))


def estimate_pair(vg, scene: Scene, v_from: View, v_to: View) -> tuple[np.ndarray, np.ndarray]:
    """H and H_inf (from -> to) from what two views see, through the code
    under test: DLT on the marks, vanishing points per rig direction."""
    D = scene.directions_W.shape[0]
    van = [
        np.array([vg.vanishing_point(v.segments[scene.segment_direction == d]) for d in range(D)])
        for v in (v_from, v_to)
    ]
    H_inf = vg.estimate_infinite_homography(
        van[0],
        van[1],
        image_points_from=v_from.segments.reshape(-1, 2),
        image_points_to=v_to.segments.reshape(-1, 2),
    )
    H = vg.scale_homography(vg.estimate_homography(v_from.points, v_to.points), H_inf, v_from.points)
    return H, H_inf


def run_noise_trials(
    num_trials: int = 200,
    sigma: float = 0.5,
    seed: int = 20240603,
    max_angle_deg: float = 150.0,
    calibration_deg: float = 30.0,
    num_s: int = 21,
    scene_kwargs: dict | None = None,
) -> NoiseResult:
    """Plan error of eq. 12 and eq. 20 under Gaussian pixel noise ``sigma`` on
    every mark and rig end point of every image (current, desired and both
    calibration images), against the true image trajectories."""
    import warnings

    from uvs.systems import vision_geometry as vg

    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, num_s)
    kw = dict(NOISE_SCENE if scene_kwargs is None else scene_kwargs)
    cam, tool, hand, angles, failures = [], [], [], [], []
    for _ in range(num_trials):
        case = random_case(rng, max_angle_deg=max_angle_deg, visible=True, **kw)
        sc = case.scene
        angles.append(case.angle_deg)
        v0 = view(sc, case.X_WC0, sigma, rng)
        v1 = view(sc, case.X_WC1, sigma, rng)
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        b = np.cross(a, rng.normal(size=3))
        b /= np.linalg.norm(b)
        calib = [view(sc, X, sigma, rng) for X in calibration_poses(case.X_WF0, sc, np.array([a, b]), calibration_deg)]
        e_cam = e_tool = e_x = np.nan
        try:
            H, H_inf = estimate_pair(vg, sc, v1, v0)
            P = vg.plan_camera_trajectory(H, H_inf, v1.points, s)
            P_true, _ = true_camera_trajectory(sc, case.X_WC0, case.X_WC1, s)
            e_cam = float(np.linalg.norm(P - P_true, axis=2).max())
            rotations = [estimate_pair(vg, sc, v0, vr) for vr in calib]
            with warnings.catch_warnings():
                warnings.simplefilter("error", vg.HandEyeRankWarning)
                x = vg.estimate_hand_eye_term(H, rotations, v1.points)
            x_true = true_hand_eye_term(sc, case.X_WC1)
            e_x = float(np.linalg.norm(x - x_true) / np.linalg.norm(x_true))
            P = vg.plan_tool_trajectory(H, H_inf, v1.points, x, s)
            P_true, _ = true_tool_trajectory(sc, case.X_WF0, case.X_WF1, s)
            e_tool = float(np.linalg.norm(P - P_true, axis=2).max())
        except ValueError as e:
            failures.append(f"{case.angle_deg:.1f} deg: {e}")
        cam.append(e_cam)
        tool.append(e_tool)
        hand.append(e_x)
    return NoiseResult(np.array(cam), np.array(tool), np.array(hand), np.array(angles), failures)


def true_homographies(scene: Scene, X_WC0: Pose, X_WC1: Pose) -> tuple[np.ndarray, np.ndarray]:
    """Exact desired -> current H and H_inf at their physical scale:
    ``H = K (R - t n1^T / d1) K^-1``, ``H_inf = K R K^-1`` with R = R_C0C1,
    t = p_C0C1 and the plane z = 0 written n1^T X + d1 = 0 in C1."""
    X_C0C1 = X_WC0.inverse() @ X_WC1
    R, t = X_C0C1.R, X_C0C1.p
    n1 = X_WC1.R.T @ np.array([0.0, 0.0, 1.0])
    d1 = float(X_WC1.p[2])
    K, K_inv = scene.K, np.linalg.inv(scene.K)
    return K @ (R - np.outer(t, n1) / d1) @ K_inv, K @ R @ K_inv
