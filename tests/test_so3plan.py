"""Tests of the SO(3) planners: completeness on random pairs, replay, hand-worked plans, cost model."""

import math

import numpy as np
import pytest

from control.core.rotations import R_x, R_z, geodesic_angle, random_rotations
from control.core.so3plan import (
    PlannerCosts,
    PlanningError,
    RotationPlan,
    plan_residual,
    so3_plan,
    zxz_solutions,
)

RHO = 0.2


def _pairs(n, seed):
    rng = np.random.default_rng(seed)
    return random_rotations(n, rng), random_rotations(n, rng)


def _check_all(n, seed, method, sigma):
    Rs, Rg = _pairs(n, seed)
    worst = 0.0
    for a, b in zip(Rs, Rg, strict=True):
        p = so3_plan(a, b, rho=RHO, sigma=sigma, method=method)
        worst = max(worst, plan_residual(p, a, b))
    return worst


@pytest.mark.parametrize("sigma_deg", [1.0, 5.0])
def test_search_solves_200_pairs_within_rho(sigma_deg):
    assert _check_all(200, 1, "search", math.radians(sigma_deg)) < RHO


def test_analytic_solves_200_pairs_exactly():
    assert _check_all(200, 2, "analytic", math.radians(1.0)) < 1e-9


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("method,sigma_deg,tol", [("search", 5.0, RHO), ("search", 1.0, RHO),
                                                   ("analytic", 1.0, 1e-9)])
def test_planners_solve_10000_pairs(method, sigma_deg, tol):
    assert _check_all(10_000, 3, method, math.radians(sigma_deg)) < tol


def test_search_connection_angle_matches_residual():
    Rs, Rg = _pairs(30, 4)
    for a, b in zip(Rs, Rg, strict=True):
        p = so3_plan(a, b, rho=RHO, sigma=math.radians(5))
        assert p.connect_angle == pytest.approx(plan_residual(p, a, b), abs=1e-7)


def test_prefilter_does_not_change_the_search_result():
    Rs, Rg = _pairs(40, 5)
    for a, b in zip(Rs, Rg, strict=True):
        p1 = so3_plan(a, b, rho=RHO, sigma=math.radians(3), prefilter=True)
        p2 = so3_plan(a, b, rho=RHO, sigma=math.radians(3), prefilter=False)
        assert (p1.psi, p1.theta, p1.phi) == (p2.psi, p2.theta, p2.phi)


def test_search_is_outward_first_found():
    # the goal is a pure theta turn of 0.5 rad: psi = 0 is tried first and the outward theta loop stops at the
    # first grid value within rho = 0.05 of 0.5, i.e. the first whole degree above 0.45 rad (25.78 deg): 26 deg
    p = so3_plan(np.eye(3), R_x(0.5), rho=0.05, sigma=math.radians(1))
    assert (p.psi, p.phi) == (0.0, 0.0)
    assert p.theta == pytest.approx(math.radians(26.0))
    assert p.connect_angle == pytest.approx(0.5 - math.radians(26.0))
    # start already within rho of the goal manifold: no move at all
    p0 = so3_plan(np.eye(3), R_z(0.7) @ R_x(0.01), rho=0.05, sigma=math.radians(1))
    assert (p0.psi, p0.theta) == (0.0, 0.0) and abs(p0.phi - 0.7) <= math.radians(1)


def test_search_warm_start_keeps_connection_guarantee():
    Rs, Rg = _pairs(30, 6)
    for a, b in zip(Rs, Rg, strict=True):
        p = so3_plan(a, b, rho=RHO, sigma=math.radians(2), prefer=(2.0, -1.0, 0.0))
        assert plan_residual(p, a, b) < RHO


def test_search_raises_when_grid_too_coarse():
    with pytest.raises(PlanningError, match="smaller sigma"):
        so3_plan(np.eye(3), R_x(0.5) @ R_z(0.3), rho=1e-3, sigma=math.radians(60))


def test_analytic_hand_worked_x_turn():
    p = so3_plan(np.eye(3), R_x(0.5), method="analytic")
    assert (p.psi, p.theta, p.phi) == pytest.approx((0.0, 0.5, 0.0), abs=1e-12)


def test_analytic_hand_worked_y_turn():
    # R_y(b) = R_z(pi/2) R_x(b) R_z(-pi/2): two symmetric solutions of equal cost
    R_y = np.array([[math.cos(0.4), 0, math.sin(0.4)], [0, 1, 0], [-math.sin(0.4), 0, math.cos(0.4)]])
    p = so3_plan(np.eye(3), R_y, method="analytic")
    assert abs(p.psi) == pytest.approx(math.pi / 2) and abs(p.phi) == pytest.approx(math.pi / 2)
    assert abs(p.theta) == pytest.approx(0.4)
    assert p.psi == pytest.approx(-p.phi)
    assert p.total_rotation == pytest.approx(math.pi + 0.4)


def test_analytic_degenerate_pure_z_turn():
    p = so3_plan(R_x(0.2), R_z(0.7) @ R_x(0.2), method="analytic")
    assert p.theta == pytest.approx(0.0, abs=1e-12)
    assert p.psi + p.phi == pytest.approx(0.7, abs=1e-12) and abs(p.psi * p.phi) < 1e-12
    assert plan_residual(p, R_x(0.2), R_z(0.7) @ R_x(0.2)) < 1e-12


def test_zxz_solutions_both_compose():
    Rs, Rg = _pairs(20, 7)
    for a, b in zip(Rs, Rg, strict=True):
        M = b @ a.T
        (p1, t1, f1), (p2, t2, f2) = zxz_solutions(M)
        assert t1 >= 0 and t2 == pytest.approx(-t1)
        for psi, th, phi in ((p1, t1, f1), (p2, t2, f2)):
            assert geodesic_angle(R_z(phi) @ R_x(th) @ R_z(psi), M) < 1e-12


def test_analytic_prefers_fewer_regrasps():
    # z turns are cheap, x turns dear: the plan with theta in [0, pi] or the other is picked on time
    costs = PlannerCosts(omega_x=0.1, omega_z=10.0, t_regrasp_z=0.0, t_push_reset_x=0.0)
    Rs, Rg = _pairs(20, 8)
    for a, b in zip(Rs, Rg, strict=True):
        p = so3_plan(a, b, method="analytic", costs=costs)
        (_, t1, _), _ = zxz_solutions(b @ a.T)
        assert abs(p.theta) == pytest.approx(abs(t1), abs=1e-12)
        assert p.exec_time <= min(RotationPlan(*s, method="analytic", sigma=1.0, costs=costs).exec_time
                                  for s in zxz_solutions(b @ a.T)) + 1e-9


def test_cost_model_hand_numbers():
    c = PlannerCosts(omega_x=math.radians(20), omega_z=math.radians(30), palm_travel=math.radians(110),
                     t_regrasp_z=2.0, x_push_angle=math.radians(30), t_push_reset_x=1.0)
    assert [c.regrasps(math.radians(d)) for d in (0, 100, 110, 120, 230)] == [0, 0, 0, 1, 2]
    assert [c.pushes(math.radians(d)) for d in (0, 10, 30, 31)] == [0, 1, 1, 2]
    assert c.time_z(math.radians(120)) == pytest.approx(4.0 + 2.0)  # 120 deg at 30 deg/s + 1 regrasp
    assert c.time_x(math.radians(40)) == pytest.approx(2.0 + 2.0)  # 40 deg at 20 deg/s + 2 pushes


def test_enumerated_steps_and_timestamps():
    c = PlannerCosts(omega_x=1.0, omega_z=1.0, palm_travel=10.0, t_regrasp_z=0.0, x_push_angle=10.0,
                     t_push_reset_x=0.0)
    p = RotationPlan(psi=0.25, theta=-0.1, phi=0.0, method="analytic", sigma=0.1, costs=c)
    modes = [s.action.mode for s in p.steps]
    stepv = [s.action.step for s in p.steps]
    assert modes == ["rot_z", "rot_z", "rot_z", "rot_x"]
    assert stepv == pytest.approx([0.1, 0.1, 0.05, -0.1])
    assert [s.t for s in p.steps] == pytest.approx([0.0, 0.1, 0.2, 0.25])
    assert sum(s.duration for s in p.steps) == pytest.approx(p.exec_time)


@pytest.mark.parametrize("method", ["search", "analytic"])
def test_replayed_steps_reach_goal(method):
    Rs, Rg = _pairs(25, 9)
    sigma = math.radians(5)
    for a, b in zip(Rs, Rg, strict=True):
        p = so3_plan(a, b, rho=RHO, sigma=sigma, method=method)
        R = a.copy()
        for st in p.steps:
            assert abs(st.action.step) <= sigma + 1e-12
            R = (R_x(st.action.step) if st.action.mode == "rot_x" else R_z(st.action.step)) @ R
        assert geodesic_angle(R, b) < (RHO if method == "search" else 1e-9)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown planning method"):
        so3_plan(np.eye(3), np.eye(3), method="rrt")
    with pytest.raises(ValueError, match="3x3"):
        so3_plan(np.eye(4), np.eye(3))
    with pytest.raises(ValueError, match="sigma"):
        so3_plan(np.eye(3), np.eye(3), sigma=0.0)
