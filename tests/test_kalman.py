"""tracking.runtime.kalman: convergence, constant-velocity prediction, gating and re-seeding, covariance by hand."""

import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from qgait.so3 import exp_so3, log_so3
from tracking.runtime.kalman import INIT_SOURCES, KalmanConfig, PoseKalman

DT = 1 / 60


def pose(rotvec_deg=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.45)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


def errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg)."""
    dr = Rotation.from_matrix(T_a[:3, :3] @ T_b[:3, :3].T).magnitude()
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1000), float(np.degrees(dr))


def settled(T: np.ndarray, steps: int = 30) -> PoseKalman:
    """A filter that has seen the still pose T for a while."""
    kf = PoseKalman(T)
    for _ in range(steps):
        kf.predict(DT)
        assert kf.update(T)
    return kf


def test_estimate_is_the_seed_pose():
    T = pose((10, -20, 30), (0.01, 0.02, 0.4))
    np.testing.assert_allclose(PoseKalman(T).T, T, atol=1e-12)


def test_constant_measurement_converges():
    T0 = pose()
    T_meas = pose((0.5, 0.0, -0.3), (0.0005, -0.0003, 0.4504))
    kf = PoseKalman(T0)
    for _ in range(60):
        kf.predict(DT)
        assert kf.update(T_meas)
    dt_mm, dr_deg = errors(kf.T, T_meas)
    assert dt_mm < 1e-4 and dr_deg < 1e-4


def test_constant_velocity_is_predicted_one_step_ahead():
    v = np.array([0.06, 0.0, -0.03])  # m/s: 1 mm and 0.5 mm per frame
    w = np.radians([10.0, 0.0, 30.0])  # rad/s about a fixed camera-frame axis
    R0 = Rotation.from_euler("x", 20, degrees=True)

    def truth(k: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = (Rotation.from_rotvec(w * k * DT) * R0).as_matrix()
        T[:3, 3] = np.array([0.0, 0.0, 0.45]) + v * k * DT
        return T

    # the noise levels pinned here (the defaults at the time of writing) so that tuning does not move the test
    cfg = KalmanConfig(accel_noise=0.02, angular_accel_noise=3.0, meas_pos_std=0.0015, meas_rot_std=0.044,
                       init_pos_std=0.002, init_rot_std=0.035, init_vel_std=0.05, init_angvel_std=0.5)
    kf = PoseKalman(truth(0), cfg)
    for k in range(1, 31):
        kf.predict(DT)
        assert kf.update(truth(k))
    ahead = copy.deepcopy(kf).predict(DT)
    dt_mm, dr_deg = errors(ahead, truth(31))
    assert dt_mm < 0.01 and dr_deg < 0.01, (dt_mm, dr_deg)
    np.testing.assert_allclose(kf.kf.x[3:6, 0], v, atol=1e-4)  # the velocity states learned the motion
    np.testing.assert_allclose(kf.kf.x[9:12, 0], w, atol=3e-3)  # 0.2 deg/s
    # a still filter would be a whole frame behind: 1.1 mm
    assert errors(kf.T, truth(31))[0] > 1.0


def test_noisy_measurements_are_smoothed():
    rng = np.random.default_rng(4)
    T_true = pose((5, 5, 5))
    kf = PoseKalman(T_true)
    raw, filtered = [], []
    for _ in range(200):
        T_meas = T_true.copy()
        T_meas[:3, 3] += rng.normal(0, 0.001, 3)
        kf.predict(DT)
        kf.update(T_meas)
        raw.append(errors(T_meas, T_true)[0])
        filtered.append(errors(kf.T, T_true)[0])
    # the posterior variance is below the measurement's whatever the tuning; how much lower is the tuning's
    # (about 7 % with the defaults: accel_noise 2 m^2/s^3 against 1 mm measurements tracks rather than smooths)
    assert np.mean(filtered[50:]) < np.mean(raw[50:])


def test_outlier_is_gated_and_leaves_the_estimate():
    T0 = pose()
    kf = settled(T0)
    jump = T0.copy()
    jump[0, 3] += 0.05
    kf.predict(DT)
    before, P_before = kf.T, kf.P
    assert kf.innovation(jump)[1] > KalmanConfig().gate_chi2
    assert kf.update(jump) is False
    np.testing.assert_array_equal(kf.T, before)
    np.testing.assert_array_equal(kf.P, P_before)
    assert kf.rejections == 1


def test_three_outliers_in_a_row_reseed_at_the_new_pose():
    T0 = pose()
    kf = settled(T0)
    jump = pose((0, 0, 20), (0.05, 0.0, 0.45))
    results = []
    for _ in range(3):
        kf.predict(DT)
        results.append(kf.update(jump))
    assert results == [False, False, True]
    np.testing.assert_allclose(kf.T, jump, atol=1e-12)
    np.testing.assert_allclose(kf.P, PoseKalman(jump).P)  # the initial uncertainty again, zero velocity
    assert not kf.kf.x[3:6].any() and not kf.kf.x[9:12].any()
    assert kf.rejections == 0


def test_a_good_measurement_resets_the_rejection_count():
    T0 = pose()
    kf = settled(T0)
    jump = T0.copy()
    jump[1, 3] += 0.05
    for T_meas, accepted in ((jump, False), (jump, False), (T0, True), (jump, False), (jump, False)):
        kf.predict(DT)
        assert kf.update(T_meas) is accepted
    assert errors(kf.T, T0)[0] < 0.1  # never re-seeded at the jump


@pytest.mark.parametrize("dt", [0.0, -0.1])
def test_predict_without_positive_dt_changes_nothing(dt):
    kf = PoseKalman(pose((1, 2, 3), (0.01, 0.0, 0.5)))
    kf.predict(DT)
    kf.update(pose((1.2, 2, 3), (0.011, 0.0, 0.5)))
    T, P = kf.T, kf.P
    np.testing.assert_array_equal(kf.predict(dt), T)
    np.testing.assert_array_equal(kf.T, T)
    np.testing.assert_array_equal(kf.P, P)


def test_covariance_grows_on_predict_and_shrinks_on_update_by_hand():
    c = KalmanConfig(accel_noise=2.0, angular_accel_noise=40.0, meas_pos_std=0.001, meas_rot_std=0.02,
                     init_pos_std=0.002, init_rot_std=0.03, init_vel_std=0.2, init_angvel_std=3.0)
    kf = PoseKalman(pose(), c)
    assert kf.pose_covariance()[0, 0] == pytest.approx(c.init_pos_std ** 2)
    kf.predict(DT)
    # one axis of a constant-velocity model: P_pp + dt^2 P_vv + q dt^3 / 3
    p_pos = c.init_pos_std ** 2 + DT ** 2 * c.init_vel_std ** 2 + c.accel_noise * DT ** 3 / 3
    p_rot = c.init_rot_std ** 2 + DT ** 2 * c.init_angvel_std ** 2 + c.angular_accel_noise * DT ** 3 / 3
    cov = kf.pose_covariance()
    assert p_pos == pytest.approx(4e-6 + 1.1111e-5 + 3.0864e-6, rel=1e-4)
    np.testing.assert_allclose(np.diag(cov), [p_pos] * 3 + [p_rot] * 3, rtol=1e-9)
    kf.update(pose())
    # a scalar update: P R / (P + R)
    r_pos, r_rot = c.meas_pos_std ** 2, c.meas_rot_std ** 2
    np.testing.assert_allclose(np.diag(kf.pose_covariance()),
                               [p_pos * r_pos / (p_pos + r_pos)] * 3 + [p_rot * r_rot / (p_rot + r_rot)] * 3,
                               rtol=1e-9)
    assert np.trace(kf.pose_covariance()) < np.trace(cov)


def test_a_per_call_measurement_noise_does_not_stick():
    kf = PoseKalman(pose())
    default_R = kf.kf.R.copy()
    kf.predict(DT)
    kf.update(pose(), R=np.eye(6) * 1e-2)
    np.testing.assert_array_equal(kf.kf.R, default_R)


# ------------------------------------------------------------------------------- initial uncertainty by source

def off_by(T: np.ndarray, rng: np.random.Generator, metres: tuple[float, float],
           degrees: tuple[float, float]) -> np.ndarray:
    """T moved by a random translation and turned by a random rotation, their sizes drawn from the ranges."""
    out = T.copy()
    d, a = rng.normal(size=3), rng.normal(size=3)
    out[:3, 3] += d / np.linalg.norm(d) * rng.uniform(*metres)
    turn = Rotation.from_rotvec(a / np.linalg.norm(a) * np.radians(rng.uniform(*degrees)))
    out[:3, :3] = turn.as_matrix() @ T[:3, :3]
    return out


@pytest.mark.parametrize("source", INIT_SOURCES)
def test_the_initial_covariance_follows_the_init_source(source):
    c = KalmanConfig()
    pos_std, rot_std = c.initial_std(source)
    cov = PoseKalman(pose(), c, source=source).pose_covariance()
    np.testing.assert_allclose(np.diag(cov), [pos_std**2] * 3 + [rot_std**2] * 3)
    assert (pos_std, rot_std) == ((c.init_pos_std, c.init_rot_std) if source == "ground_truth" else c.init_std[source])


def test_an_unknown_init_source_is_refused():
    with pytest.raises(ValueError, match="'guess'"):
        PoseKalman(pose(), source="guess")


@pytest.mark.parametrize("source", ["pose_file", "registration"])
def test_a_plausible_first_correction_of_an_imprecise_first_pose_is_taken(source):
    """From a first pose 2-4 cm and 15-25 deg off, the first measurement of the truth passes the gate and
    replaces the initial pose, in every one of 20 trials; from ground truth the same one is gated away."""
    rng = np.random.default_rng(7)
    truth = pose((5, -10, 20), (0.01, -0.02, 0.45))
    for _ in range(20):
        start = off_by(truth, rng, (0.02, 0.04), (15.0, 25.0))
        loose = PoseKalman(start, source=source)
        loose.predict(DT)
        assert loose.update(truth) and loose.rejections == 0
        dt_mm, dr_deg = errors(loose.T, truth)
        assert dt_mm < 2.0 and dr_deg < 2.0, (dt_mm, dr_deg)  # the correction was taken, not averaged away
        tight = PoseKalman(start, source="ground_truth")
        tight.predict(DT)
        P_before = tight.P
        assert not tight.update(truth)  # a ground-truth start keeps its tight covariance and gates this away
        np.testing.assert_array_equal(tight.P, P_before)


def test_closed_forms_match_scipy_rotations():
    rng = np.random.default_rng(3)
    for angle in (0.0, 1e-9, 1e-4, 0.3, 2.0, np.pi - 1e-6, np.pi):
        axis = rng.normal(size=3)
        w = axis / np.linalg.norm(axis) * angle
        R = Rotation.from_rotvec(w).as_matrix()
        np.testing.assert_allclose(exp_so3(w), R, atol=1e-12)
        back = log_so3(R)
        np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), R, atol=1e-7)
