"""A constant-velocity Kalman filter on SE(3) poses (filterpy), error state on so(3).

State (12): position p (m) and velocity v (m/s) of the object origin in the camera frame, and a
rotation error theta (rad) with angular velocity w (rad/s), both in the camera frame, about a
reference rotation R_ref. After every predict and update, theta is folded into R_ref and reset to
zero, so the filter always linearizes about the current estimate. Measurements (6): a position and a
rotation (as the rotation vector of R_meas R_ref^T), gated by their Mahalanobis distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class KalmanConfig:
    """Noise levels in SI units: accelerations (m/s^2, rad/s^2) as white-noise spectral densities,
    measurement standard deviations (m, rad), and the gate (squared Mahalanobis distance, 6 dof)."""

    accel_noise: float = 0.02  # in-hand motion is slow: these were tuned on the cube benchmark sequence
    angular_accel_noise: float = 3.0
    meas_pos_std: float = 0.0015
    meas_rot_std: float = float(np.radians(2.5))
    init_pos_std: float = 0.002
    init_rot_std: float = float(np.radians(2.0))
    init_vel_std: float = 0.05
    init_angvel_std: float = 0.5
    gate_chi2: float = 22.46  # chi-square 6 dof, p = 0.999
    reset_after_rejections: int = 3  # consecutive rejected measurements before the filter is re-seeded


def _cv_blocks(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition and process noise of one axis of a constant-velocity model over dt seconds."""
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    return F, Q


class PoseKalman:
    """The filter; ``T`` is the current estimate (4x4), ``P`` its 12x12 covariance."""

    def __init__(self, T_cam_obj: np.ndarray, cfg: KalmanConfig = KalmanConfig()):
        self.cfg = cfg
        self.kf = KalmanFilter(dim_x=12, dim_z=6)
        self.kf.H = np.zeros((6, 12))
        self.kf.H[0:3, 0:3] = np.eye(3)
        self.kf.H[3:6, 6:9] = np.eye(3)
        self.kf.R = np.diag([cfg.meas_pos_std**2] * 3 + [cfg.meas_rot_std**2] * 3)
        self.rejections = 0
        self.reset(T_cam_obj)

    def reset(self, T_cam_obj: np.ndarray) -> None:
        """Re-seed the filter at a pose with zero velocity and the initial uncertainty."""
        c = self.cfg
        self.R_ref = np.asarray(T_cam_obj, float)[:3, :3].copy()
        self.kf.x = np.zeros((12, 1))
        self.kf.x[0:3, 0] = np.asarray(T_cam_obj, float)[:3, 3]
        self.kf.P = np.diag([c.init_pos_std**2] * 3 + [c.init_vel_std**2] * 3 + [c.init_rot_std**2] * 3
                            + [c.init_angvel_std**2] * 3)
        self.rejections = 0

    @property
    def T(self) -> np.ndarray:
        """The current pose estimate, 4x4."""
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(self.kf.x[6:9, 0]).as_matrix() @ self.R_ref
        T[:3, 3] = self.kf.x[0:3, 0]
        return T

    @property
    def P(self) -> np.ndarray:
        """The 12x12 state covariance (position, velocity, rotation, angular velocity)."""
        return self.kf.P.copy()

    def pose_covariance(self) -> np.ndarray:
        """The 6x6 covariance of (position m, rotation rad)."""
        idx = [0, 1, 2, 6, 7, 8]
        return self.kf.P[np.ix_(idx, idx)].copy()

    def set_rotation(self, R: np.ndarray) -> None:
        """Replace the rotation estimate (3x3) and zero the angular velocity, keeping the translation state."""
        self.R_ref = np.asarray(R, float).copy()
        self.kf.x[6:12, 0] = 0.0

    def _fold(self) -> None:
        """Move the rotation error into the reference rotation."""
        self.R_ref = Rotation.from_rotvec(self.kf.x[6:9, 0]).as_matrix() @ self.R_ref
        self.kf.x[6:9, 0] = 0.0

    def predict(self, dt: float) -> np.ndarray:
        """Advance the estimate by dt seconds (dt <= 0 leaves it unchanged); returns the predicted pose."""
        if dt > 0:
            F = np.eye(12)
            Q = np.zeros((12, 12))
            for base, q in ((0, self.cfg.accel_noise), (6, self.cfg.angular_accel_noise)):
                f, qq = _cv_blocks(dt, q)
                for axis in range(3):
                    i, j = base + axis, base + 3 + axis
                    F[np.ix_([i, j], [i, j])] = f
                    Q[np.ix_([i, j], [i, j])] = qq
            self.kf.F, self.kf.Q = F, Q
            self.kf.predict()
            self._fold()
        return self.T

    def innovation(self, T_meas: np.ndarray, R: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """The measurement residual (6,) and its squared Mahalanobis distance (noise R, default the filter's)."""
        z = self._measurement(T_meas)
        y = z - self.kf.H @ self.kf.x
        S = self.kf.H @ self.kf.P @ self.kf.H.T + (self.kf.R if R is None else R)
        return y[:, 0], float((y.T @ np.linalg.solve(S, y))[0, 0])

    def _measurement(self, T_meas: np.ndarray) -> np.ndarray:
        """A pose as the filter's measurement vector (position, rotation vector about R_ref)."""
        T_meas = np.asarray(T_meas, float)
        rot = Rotation.from_matrix(T_meas[:3, :3] @ self.R_ref.T).as_rotvec()
        return np.concatenate([T_meas[:3, 3], rot])[:, None]

    def update(self, T_meas: np.ndarray, R: np.ndarray | None = None) -> bool:
        """Fuse a pose measurement (optionally with its own 6x6 noise covariance); returns False when the
        gate rejected it. After ``reset_after_rejections`` rejections in a row the filter is re-seeded at
        the measurement (the object really moved: a push, a regrasp)."""
        _, d2 = self.innovation(T_meas, R)
        if d2 > self.cfg.gate_chi2:
            self.rejections += 1
            if self.rejections >= self.cfg.reset_after_rejections:
                self.reset(T_meas)
                return True
            return False
        self.rejections = 0
        self.kf.update(self._measurement(T_meas), R=R)  # filterpy uses R for this call only
        self._fold()
        return True
