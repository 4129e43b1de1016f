"""A constant-velocity Kalman filter on SE(3) poses, error state on so(3), in plain numpy.

State (12): position p (m) and velocity v (m/s) of the object origin in the camera frame, and a
rotation error theta (rad) with angular velocity w (rad/s), both in the camera frame, about a
reference rotation R_ref. After every predict and update, theta is folded into R_ref and reset to
zero, so the filter always linearizes about the current estimate. Measurements (6): a position and a
rotation (as the rotation vector of R_meas R_ref^T), gated by their Mahalanobis distance.

The equations are the textbook ones (the update in Joseph form, as filterpy's KalmanFilter, which this
module used before, computes them); the 12x12 matrices are built once per time step and the rotations
go through closed-form exponential and logarithm maps, so one predict + update costs tens of
microseconds. The initial uncertainty depends on where the first pose came from (``INIT_SOURCES``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from qgait.so3 import exp_so3, log_so3

INIT_SOURCES = ("ground_truth", "pose_file", "registration")
"""Where a first pose (or a re-seed) can come from: the scene's ground truth (simulation, a test), a pose
file the user gives (a previous run, a hand-measured pose), or global registration in the depth image."""


def _default_init_std() -> dict[str, tuple[float, float]]:
    return {"pose_file": (0.03, float(np.radians(20.0))), "registration": (0.03, float(np.radians(20.0)))}


@dataclass(frozen=True)
class KalmanConfig:
    """Noise levels in SI units: accelerations (m/s^2, rad/s^2) as white-noise spectral densities,
    measurement standard deviations (m, rad), and the gate (squared Mahalanobis distance, 6 dof).

    ``init_pos_std`` / ``init_rot_std`` are the initial uncertainty of a ground-truth pose; ``init_std`` gives
    those of the other init sources (INIT_SOURCES), position (m) and rotation (rad): wide for a pose file or a
    registration, whose poses can be a few
    centimetres and tens of degrees off, so that the first measurement (the network + ICP from that pose)
    passes the gate and replaces the initial pose instead of being gated away for ``reset_after_rejections``
    frames. With (3 cm, 20 deg) a first correction of 4 cm and 25 deg has a squared distance of about
    1.8 + 1.6 = 3.4, far inside the gate; from ground truth (2 mm, 2 deg) the same one is rejected."""

    accel_noise: float = 0.02  # in-hand motion is slow: these were tuned on the cube benchmark sequence
    angular_accel_noise: float = 3.0
    meas_pos_std: float = 0.0015
    meas_rot_std: float = float(np.radians(2.5))
    init_pos_std: float = 0.002  # a ground-truth first pose
    init_rot_std: float = float(np.radians(2.0))
    init_vel_std: float = 0.05
    init_angvel_std: float = 0.5
    gate_chi2: float = 22.46  # chi-square 6 dof, p = 0.999
    reset_after_rejections: int = 3  # consecutive rejected measurements before the filter is re-seeded
    init_std: dict[str, tuple[float, float]] = field(default_factory=_default_init_std)

    def initial_std(self, source: str) -> tuple[float, float]:
        """(position m, rotation rad) initial standard deviations for a pose from ``source`` (ValueError
        for a source not in INIT_SOURCES or missing from init_std)."""
        if source == "ground_truth":
            return self.init_pos_std, self.init_rot_std
        if source not in INIT_SOURCES or source not in self.init_std:
            raise ValueError(f"init source {source!r}: use one of {', '.join(INIT_SOURCES)} (KalmanConfig.init_std "
                             f"has {', '.join(self.init_std)})")
        return self.init_std[source]


_POS, _VEL, _ROT, _ANG = np.arange(0, 3), np.arange(3, 6), np.arange(6, 9), np.arange(9, 12)
_MEAS = np.concatenate([_POS, _ROT])  # the state entries a pose measurement observes


class _State:
    """The filter's state mean ``x`` (12, 1), covariance ``P`` (12, 12), default measurement noise ``R``
    (6, 6) and measurement matrix ``H`` (6, 12)."""

    def __init__(self, R: np.ndarray):
        self.x = np.zeros((12, 1))
        self.P = np.eye(12)
        self.R = R
        self.H = np.zeros((6, 12))
        self.H[np.arange(6), _MEAS] = 1.0


class PoseKalman:
    """The filter; ``T`` is the current estimate (4x4), ``P`` its 12x12 covariance. ``source`` (INIT_SOURCES)
    chooses the initial position and rotation uncertainty (KalmanConfig.init_std)."""

    def __init__(self, T_cam_obj: np.ndarray, cfg: KalmanConfig = KalmanConfig(), source: str = "ground_truth"):
        self.cfg = cfg
        self.kf = _State(np.diag([cfg.meas_pos_std**2] * 3 + [cfg.meas_rot_std**2] * 3))
        self.rejections = 0
        self.gated = False  # whether the gate rejected the last measurement (re-seeded at it or not)
        self._dt: float | None = None
        self._F = self._Q = None
        self.reset(T_cam_obj, source)

    def reset(self, T_cam_obj: np.ndarray, source: str = "ground_truth") -> None:
        """Re-seed the filter at a pose with zero velocity and the initial uncertainty of ``source``."""
        c = self.cfg
        pos_std, rot_std = c.initial_std(source)
        self.R_ref = np.asarray(T_cam_obj, float)[:3, :3].copy()
        self.kf.x = np.zeros((12, 1))
        self.kf.x[0:3, 0] = np.asarray(T_cam_obj, float)[:3, 3]
        self.kf.P = np.diag([pos_std**2] * 3 + [c.init_vel_std**2] * 3 + [rot_std**2] * 3
                            + [c.init_angvel_std**2] * 3)
        self.rejections = 0

    @property
    def T(self) -> np.ndarray:
        """The current pose estimate, 4x4."""
        T = np.eye(4)
        T[:3, :3] = exp_so3(self.kf.x[6:9, 0]) @ self.R_ref
        T[:3, 3] = self.kf.x[0:3, 0]
        return T

    @property
    def P(self) -> np.ndarray:
        """The 12x12 state covariance (position, velocity, rotation, angular velocity)."""
        return self.kf.P.copy()

    def pose_covariance(self) -> np.ndarray:
        """The 6x6 covariance of (position m, rotation rad)."""
        return self.kf.P[np.ix_(_MEAS, _MEAS)]

    def set_rotation(self, R: np.ndarray) -> None:
        """Replace the rotation estimate (3x3) and zero the angular velocity, keeping the translation state."""
        self.R_ref = np.asarray(R, float).copy()
        self.kf.x[6:12, 0] = 0.0

    def _fold(self) -> None:
        """Move the rotation error into the reference rotation."""
        self.R_ref = exp_so3(self.kf.x[6:9, 0]) @ self.R_ref
        self.kf.x[6:9, 0] = 0.0

    def _transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """F and Q of the constant-velocity model over dt (per axis [[1, dt], [0, 1]] and
        q [[dt^3/3, dt^2/2], [dt^2/2, dt]]), cached for the last dt."""
        if dt != self._dt:
            F, Q = np.eye(12), np.zeros((12, 12))
            for lo, hi, q in ((_POS, _VEL, self.cfg.accel_noise), (_ROT, _ANG, self.cfg.angular_accel_noise)):
                F[lo, hi] = dt
                Q[lo, lo] = q * dt**3 / 3
                Q[lo, hi] = Q[hi, lo] = q * dt**2 / 2
                Q[hi, hi] = q * dt
            self._dt, self._F, self._Q = dt, F, Q
        return self._F, self._Q

    def predict(self, dt: float) -> np.ndarray:
        """Advance the estimate by dt seconds (dt <= 0 leaves it unchanged); returns the predicted pose."""
        if dt > 0:
            F, Q = self._transition(float(dt))
            self.kf.x = F @ self.kf.x
            self.kf.P = F @ self.kf.P @ F.T + Q
            self._fold()
        return self.T

    def innovation(self, T_meas: np.ndarray, R: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """The measurement residual (6,) and its squared Mahalanobis distance (noise R, default the filter's)."""
        y, S = self._residual(self._measurement(T_meas), R)
        return y[:, 0], float((y.T @ np.linalg.solve(S, y))[0, 0])

    def _residual(self, z: np.ndarray, R: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        y = z - self.kf.x[_MEAS]
        S = self.kf.P[np.ix_(_MEAS, _MEAS)] + (self.kf.R if R is None else R)
        return y, S

    def _measurement(self, T_meas: np.ndarray) -> np.ndarray:
        """A pose as the filter's measurement vector (position, rotation vector about R_ref)."""
        T_meas = np.asarray(T_meas, float)
        rot = log_so3(T_meas[:3, :3] @ self.R_ref.T)
        return np.concatenate([T_meas[:3, 3], rot])[:, None]

    def update(self, T_meas: np.ndarray, R: np.ndarray | None = None) -> bool:
        """Fuse a pose measurement (optionally with its own 6x6 noise covariance, for this call only); returns
        False when the gate rejected it. After ``reset_after_rejections`` rejections in a row the filter is
        re-seeded at the measurement (the object really moved: a push, a regrasp) and True is returned; ``gated``
        says whether the gate rejected this measurement, either way."""
        z = self._measurement(T_meas)
        y, S = self._residual(z, R)
        S_inv = np.linalg.inv(S)
        d2 = float((y.T @ S_inv @ y)[0, 0])
        self.gated = d2 > self.cfg.gate_chi2
        if self.gated:
            self.rejections += 1
            if self.rejections >= self.cfg.reset_after_rejections:
                self.reset(T_meas)
                return True
            return False
        self.rejections = 0
        P = self.kf.P
        K = P[:, _MEAS] @ S_inv  # P H^T S^-1
        self.kf.x = self.kf.x + K @ y
        I_KH = np.eye(12)
        I_KH[:, _MEAS] -= K
        self.kf.P = I_KH @ P @ I_KH.T + K @ (self.kf.R if R is None else R) @ K.T
        self._fold()
        return True
