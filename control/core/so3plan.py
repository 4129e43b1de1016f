"""SO(3) finger-gait planning with the two rotation modes (paper Alg. 1) and an exact analytic planner.

Both planners return a :class:`RotationPlan` ``(psi, theta, phi)`` (rad) with

    R_g ~= R_z(phi) @ R_x(theta) @ R_z(psi) @ R_s

i.e. the object (``R = R_hand_obj``) is first turned by ``psi`` about the hand z axis (palm rotary), then by
``theta`` about the hand x axis (finger pushing), then by ``phi`` about z again. Any rotation decomposes this
way (proper z-x-z Euler angles, extrinsic).

``method="search"`` is the paper's Algorithm 1: candidate steps ``[0, s, -s, 2s, -2s, ..., pi, -pi]``
(``s = pi / ceil(pi / sigma)``, the largest grid step <= sigma that lands on pi exactly), the expanded goal
manifold ``{R_z(phi) R_g}`` sampled at the same spacing in a cKDTree (flattened 3x3 matrices, whose
Euclidean distance 2 sqrt(2) sin(angle / 2) is monotone in the rotation angle), and the outward forward search
over ``psi`` then ``theta``, connecting at the first candidate (in that outward order) whose geodesic distance
to the manifold is below ``rho``. The inner loop over ``theta`` is vectorized over blocks of ``psi``.
Choices where the paper is silent: the connection test uses the geodesic angle (not the roll-pitch-yaw
``dist_R``, which is not a metric); the returned ``phi`` is the manifold sample found by the tree, so the
composed rotation is within ``rho`` (geodesic) of ``R_g`` by construction. With ``prefilter=True`` (default)
candidates are first screened by an exact necessary condition (the hand-z row of a rotation is unchanged
by ``R_z(phi)``, so ``angle <= rho`` needs ``x2 . g2 >= cos(rho)`` with ``x2``, ``g2`` the third rows);
it prunes most tree queries and returns the same plan as without it.

``method="analytic"``: the z-x-z decomposition of ``R_g R_s^T`` has two solutions, ``(psi, theta, phi)`` and
``(psi + pi, -theta, phi + pi)``, and each angle may be executed the short or the long way round (+-2 pi);
the planner picks the combination with the least execution time under :class:`PlannerCosts` (mode speeds,
a regrasp every ``palm_travel`` of palm rotation, a finger reset every ``x_push_angle`` of pushing). When
``theta`` is 0 or pi only ``psi +- phi`` is determined: all of the z turn is put in ``psi``.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from control.core.rotations import R_x, R_z, angle_of_chord, chord_of_angle, geodesic_angle
from hand.modelq.modes import ModeAction

METHODS = ("search", "analytic")


class PlanningError(RuntimeError):
    """No plan found (search only: ``sigma`` too coarse for ``rho``)."""


@dataclass(frozen=True)
class PlannerCosts:
    """Execution-time model of the two rotation modes (used to pick the analytic solution and for timestamps).

    The defaults are placeholders until measured on the hand (the hand package owns the real numbers):
    ``omega_x``/``omega_z`` rad/s, ``palm_travel`` rad of palm rotary travel between regrasps (110 deg on the
    Model Q), ``t_regrasp_z`` s per regrasp, ``x_push_angle`` rad of roll per finger push,
    ``t_push_reset_x`` s per push reset.
    """

    omega_x: float = math.radians(20.0)
    omega_z: float = math.radians(30.0)
    palm_travel: float = math.radians(110.0)
    t_regrasp_z: float = 2.0
    x_push_angle: float = math.radians(30.0)
    t_push_reset_x: float = 1.0

    def __post_init__(self) -> None:
        for name in ("omega_x", "omega_z", "palm_travel", "x_push_angle"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"PlannerCosts.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("t_regrasp_z", "t_push_reset_x"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"PlannerCosts.{name} must be >= 0, got {getattr(self, name)!r}")

    def regrasps(self, a: float) -> int:
        """Palm regrasps needed to turn |a| (rad) about z: one per full ``palm_travel`` beyond the first."""
        return max(0, math.ceil(abs(a) / self.palm_travel - 1e-12) - 1)

    def pushes(self, a: float) -> int:
        """Number of finger pushes needed to roll |a| (rad) about x."""
        return max(0, math.ceil(abs(a) / self.x_push_angle - 1e-12))

    def time_z(self, a: float) -> float:
        """Execution time (s) of a z turn of ``a`` rad."""
        return abs(a) / self.omega_z + self.regrasps(a) * self.t_regrasp_z

    def time_x(self, a: float) -> float:
        """Execution time (s) of an x turn of ``a`` rad."""
        return abs(a) / self.omega_x + self.pushes(a) * self.t_push_reset_x


DEFAULT_COSTS = PlannerCosts()


@dataclass(frozen=True)
class PlanStep:
    """One enumerated step of a plan: start time ``t`` (s from plan start), ``duration`` (s), the action."""

    t: float
    duration: float
    action: ModeAction


@dataclass(frozen=True)
class RotationPlan:
    """A z-x-z rotation plan ``R_g ~= R_z(phi) R_x(theta) R_z(psi) R_s`` (angles in rad).

    ``sigma`` is the maximum step (rad) of the enumerated sequence, ``connect_angle`` the geodesic distance
    (rad) from the composed rotation to ``R_g`` as known to the planner (0 for analytic), ``method`` which
    planner produced it. ``steps`` (computed on first access) lists the mode steps with timestamps.
    """

    psi: float
    theta: float
    phi: float
    method: str
    sigma: float
    connect_angle: float = 0.0
    costs: PlannerCosts = field(default=DEFAULT_COSTS, repr=False, compare=False)

    @property
    def total_rotation(self) -> float:
        """Total commanded rotation |psi| + |theta| + |phi| (rad)."""
        return abs(self.psi) + abs(self.theta) + abs(self.phi)

    @property
    def exec_time(self) -> float:
        """Predicted execution time (s) under ``costs``."""
        c = self.costs
        return c.time_z(self.psi) + c.time_x(self.theta) + c.time_z(self.phi)

    def segments(self) -> tuple[tuple[str, float], ...]:
        """The three mode segments in execution order: (('rot_z', psi), ('rot_x', theta), ('rot_z', phi))."""
        return (("rot_z", self.psi), ("rot_x", self.theta), ("rot_z", self.phi))

    def first_action(self, max_step: float | None = None, min_angle: float = 0.0) -> ModeAction | None:
        """First action: the first segment with |angle| > ``min_angle``, its step limited to ``max_step``."""
        lim = self.sigma if max_step is None else max_step
        for mode, a in self.segments():
            if abs(a) > min_angle:
                return ModeAction(mode, math.copysign(min(abs(a), lim), a))
        return None

    def compose(self, R_s: np.ndarray) -> np.ndarray:
        """The rotation reached by executing the plan from ``R_s``: R_z(phi) R_x(theta) R_z(psi) R_s."""
        return R_z(self.phi) @ R_x(self.theta) @ R_z(self.psi) @ np.asarray(R_s, float)

    @cached_property
    def steps(self) -> tuple[PlanStep, ...]:
        """The enumerated plan: steps of exactly ``sigma`` (a segment's last one shorter), timestamps in s.

        A step's duration is its angle over the mode speed plus the regrasp (z) or push-reset (x) time of any
        regrasp or reset that falls inside it (paper Fig. 4d).
        """
        c = self.costs
        out: list[PlanStep] = []
        t = 0.0
        for mode, a in self.segments():
            n_full = int(abs(a) // self.sigma)
            rest = abs(a) - n_full * self.sigma
            sizes = [self.sigma] * n_full + ([rest] if rest > 1e-12 else [])
            cum = 0.0
            for size in sizes:
                if mode == "rot_z":
                    extra = (c.regrasps(cum + size) - c.regrasps(cum)) * c.t_regrasp_z
                    dur = size / c.omega_z + extra
                else:
                    extra = (c.pushes(cum + size) - c.pushes(cum)) * c.t_push_reset_x
                    dur = size / c.omega_x + extra
                out.append(PlanStep(t, dur, ModeAction(mode, math.copysign(size, a))))
                t += dur
                cum += size
        return tuple(out)


# ---------------------------------------------------------------------------------------------- search


@dataclass(frozen=True)
class _Grid:
    """Outward candidate steps of one grid: angles, cos, sin (each (2n+1,)) and the manifold phis (2n,)."""

    step: float
    angles: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    phis: np.ndarray


_GRIDS: dict[int, _Grid] = {}
_MANIFOLDS: OrderedDict[tuple[bytes, int], cKDTree] = OrderedDict()
_MANIFOLD_CACHE_SIZE = 32


def _grid(sigma: float) -> _Grid:
    """Candidate steps [0, s, -s, ..., pi, -pi] with s = pi / ceil(pi / sigma) (cached per grid size)."""
    n = max(1, math.ceil(math.pi / sigma - 1e-9))
    g = _GRIDS.get(n)
    if g is None:
        s = math.pi / n
        k = np.arange(1, n + 1) * s
        angles = np.concatenate([[0.0], np.stack([k, -k], axis=1).ravel()])
        phis = np.arange(-n + 1, n + 1) * s
        g = _Grid(s, angles, np.cos(angles), np.sin(angles), phis)
        _GRIDS[n] = g
    return g


def goal_manifold_tree(R_g: np.ndarray, sigma: float) -> cKDTree:
    """cKDTree of the expanded goal manifold {R_z(phi) R_g}, phi on the sigma grid (flattened matrices).

    Built once per (goal, grid) and kept in a small LRU cache, so replanning toward the same goal reuses it.
    """
    g = _grid(sigma)
    key = (np.ascontiguousarray(R_g, dtype=float).tobytes(), len(g.phis))
    tree = _MANIFOLDS.get(key)
    if tree is not None:
        _MANIFOLDS.move_to_end(key)
        return tree
    pts = np.matmul(R_z(g.phis), np.asarray(R_g, float)).reshape(-1, 9)
    tree = cKDTree(pts)
    _MANIFOLDS[key] = tree
    if len(_MANIFOLDS) > _MANIFOLD_CACHE_SIZE:
        _MANIFOLDS.popitem(last=False)
    return tree


def clear_tree_cache() -> None:
    """Forget all cached goal-manifold trees (benchmarks use it to time cold planning)."""
    _MANIFOLDS.clear()


def _search(R_s: np.ndarray, R_g: np.ndarray, rho: float, sigma: float, costs: PlannerCosts,
            prefilter: bool, psi_block: int, center: tuple[float, float]) -> RotationPlan:
    """The paper's Algorithm 1 (see module docstring); ``center`` = (psi0, theta0) shifts the outward order."""
    g = _grid(sigma)
    tree = goal_manifold_tree(R_g, sigma)
    thr = chord_of_angle(rho)
    psi0, theta0 = center
    psis = g.angles if psi0 == 0.0 else _wrap_array(psi0 + g.angles)
    if theta0 == 0.0:
        thetas, c, s = g.angles, g.cos, g.sin
    else:
        thetas = _wrap_array(theta0 + g.angles)
        c, s = np.cos(thetas), np.sin(thetas)
    # A[p] = R_z(psi_p) R_s for every psi candidate; X(p, t) = R_x(theta_t) A[p] row by row:
    # row0 = A0, row1 = c A1 - s A2, row2 = s A1 + c A2.
    A = np.matmul(R_z(psis), R_s)
    n_psi = len(psis)
    if prefilter:
        g2 = R_g[2]
        a1 = A[:, 1, :] @ g2
        a2 = A[:, 2, :] @ g2
        cos_rho = math.cos(rho) - 1e-12
    for p0 in range(0, n_psi, psi_block):
        Ab = A[p0:p0 + psi_block]
        if prefilter:
            sl = slice(p0, p0 + psi_block)
            ok = (s[None, :] * a1[sl, None] + c[None, :] * a2[sl, None]) >= cos_rho
            pi_, ti = np.nonzero(ok)  # row-major: psi order, then theta order, as the paper's nested loops
            if len(pi_) == 0:
                continue
        else:
            pi_, ti = np.divmod(np.arange(len(Ab) * len(c)), len(c))
        Ap = Ab[pi_]
        cc, ss = c[ti, None], s[ti, None]
        X = np.empty((len(pi_), 3, 3))
        X[:, 0, :] = Ap[:, 0, :]
        X[:, 1, :] = cc * Ap[:, 1, :] - ss * Ap[:, 2, :]
        X[:, 2, :] = ss * Ap[:, 1, :] + cc * Ap[:, 2, :]
        d, j = tree.query(X.reshape(-1, 9), distance_upper_bound=thr)
        hit = np.flatnonzero(d < thr)  # X ~= R_z(phi_m) R_g, so the plan's last turn is -phi_m
        if len(hit):
            k = hit[0]
            return RotationPlan(psi=float(psis[p0 + pi_[k]]), theta=float(thetas[ti[k]]),
                                phi=_wrap(-float(g.phis[j[k]])), method="search", sigma=sigma,
                                connect_angle=float(angle_of_chord(d[k])), costs=costs)
    raise PlanningError(
        f"Algorithm 1 found no connection with rho={rho:.4g} rad and sigma={sigma:.4g} rad; "
        "use a smaller sigma (about rho / 1.5 or less) or a larger rho")


# -------------------------------------------------------------------------------------------- analytic


def _wrap(a: float) -> float:
    """Wrap ``a`` (rad) into (-pi, pi]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def _best_wrap(a: float, cost) -> tuple[float, float]:
    """The cheaper of ``a`` and its other way round ``a -+ 2 pi`` under ``cost``: (angle, cost)."""
    a = _wrap(a)
    alt = a - math.copysign(2.0 * math.pi, a) if a != 0.0 else 0.0
    ca, calt = cost(a), cost(alt)
    return (a, ca) if ca <= calt else (alt, calt)


def zxz_solutions(M: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Both z-x-z decompositions (psi, theta, phi) (rad) of ``M = R_z(phi) R_x(theta) R_z(psi)``.

    The first has theta in [0, pi], the second is (psi + pi, -theta, phi + pi), wrapped into (-pi, pi].
    ``phi`` comes from M's third column; ``theta`` and ``psi`` are then read from ``R_z(-phi) M`` so that the
    composition matches ``M`` to rounding even when theta is near 0 or pi (phi is then set to 0).
    """
    m = M.tolist()
    m02, m12 = m[0][2], m[1][2]
    phi0 = math.atan2(m02, -m12) if math.hypot(m02, m12) > 1e-12 else 0.0
    sols = []
    for phi in (phi0, _wrap(phi0 + math.pi)):
        cp, sp = math.cos(phi), math.sin(phi)
        # N = R_z(-phi) M = R_x(theta) R_z(psi): N00 = cos psi, N01 = -sin psi, N12 = -sin theta, N22 = cos th
        n00 = cp * m[0][0] + sp * m[1][0]
        n01 = cp * m[0][1] + sp * m[1][1]
        n12 = -sp * m[0][2] + cp * m[1][2]
        theta = math.atan2(-n12, m[2][2])
        psi = math.atan2(-n01, n00)
        sols.append((psi, theta, phi))
    return sols[0], sols[1]


def _analytic(R_s: np.ndarray, R_g: np.ndarray, sigma: float, costs: PlannerCosts,
              prefer: tuple[float, float, float] | None, switch_margin: float) -> RotationPlan:
    """Exact least-time z-x-z plan (see module docstring), with optional hysteresis toward ``prefer``."""
    best = None
    cands = []
    for psi, theta, phi in zxz_solutions(R_g @ R_s.T):
        if prefer is None:
            psi, c1 = _best_wrap(psi, costs.time_z)
            theta, c2 = _best_wrap(theta, costs.time_x)
            phi, c3 = _best_wrap(phi, costs.time_z)
            total = c1 + c2 + c3
            if best is None or total < best[0] - 1e-12:
                best = (total, psi, theta, phi)
        else:
            for vp in _wraps(psi):
                for vt in _wraps(theta):
                    for vf in _wraps(phi):
                        cands.append((costs.time_z(vp) + costs.time_x(vt) + costs.time_z(vf), vp, vt, vf))
    if prefer is not None:
        near = min(cands, key=lambda c: abs(c[1] - prefer[0]) + abs(c[2] - prefer[1]) + abs(c[3] - prefer[2]))
        cheapest = min(cands, key=lambda c: c[0])
        best = cheapest if cheapest[0] < near[0] - switch_margin else near
    _, psi, theta, phi = best
    return RotationPlan(psi=psi, theta=theta, phi=phi, method="analytic", sigma=sigma, costs=costs)


def _wraps(a: float) -> tuple[float, float]:
    """The two ways round of angle ``a`` (rad): wrapped into (-pi, pi] and the same minus/plus 2 pi."""
    a = _wrap(a)
    return a, (a - math.copysign(2.0 * math.pi, a) if a != 0.0 else 2.0 * math.pi)


def _wrap_array(a: np.ndarray) -> np.ndarray:
    """Wrap an array of angles (rad) into (-pi, pi]."""
    return math.pi - np.mod(math.pi - a, 2.0 * math.pi)


# ------------------------------------------------------------------------------------------------- API


def so3_plan(R_s: np.ndarray, R_g: np.ndarray, rho: float = 0.2, sigma: float = math.radians(1.0),
             method: str = "search", costs: PlannerCosts = DEFAULT_COSTS, prefilter: bool = True,
             psi_block: int = 16, prefer: tuple[float, float, float] | None = None,
             switch_margin: float = 0.0) -> RotationPlan:
    """Plan the object's rotation from ``R_s`` to ``R_g`` (3x3 ``R_hand_obj``) with the two rotation modes.

    ``rho`` (rad): connection radius of the search; ``sigma`` (rad): step of the search grid and the largest
    step of the enumerated plan; ``method``: "search" (paper Alg. 1) or "analytic" (exact, least time under
    ``costs``). ``prefilter`` and ``psi_block`` tune the search only.

    ``prefer`` = (psi, theta, phi) (rad), for replanning in a loop, is the remainder of the previous plan:
    the search then runs its outward order around (psi, theta) instead of (0, 0) (same connection test), and
    the analytic planner keeps the decomposition (solution and wrap) nearest to it unless another one is
    faster by more than ``switch_margin`` (s). Without it both planners behave as described above.
    Raises :class:`PlanningError` when the search finds no connection and ``ValueError`` on bad arguments.
    """
    if method not in METHODS:
        raise ValueError(f"unknown planning method {method!r}: expected one of {METHODS}")
    if not (sigma > 0.0 and math.isfinite(sigma)):
        raise ValueError(f"sigma must be a positive angle in rad, got {sigma!r}")
    R_s = np.asarray(R_s, dtype=float)
    R_g = np.asarray(R_g, dtype=float)
    if R_s.shape != (3, 3) or R_g.shape != (3, 3):
        raise ValueError(f"R_s and R_g must be 3x3 rotation matrices, got shapes {R_s.shape} and {R_g.shape}")
    if method == "analytic":
        return _analytic(R_s, R_g, sigma, costs, prefer, switch_margin)
    if not (0.0 < rho <= math.pi):
        raise ValueError(f"rho must be in (0, pi] rad, got {rho!r}")
    center = (0.0, 0.0) if prefer is None else (float(prefer[0]), float(prefer[1]))
    return _search(R_s, R_g, rho, sigma, costs, prefilter, max(1, int(psi_block)), center)


def plan_residual(plan: RotationPlan, R_s: np.ndarray, R_g: np.ndarray) -> float:
    """Geodesic angle (rad) between the rotation the plan reaches from ``R_s`` and the goal ``R_g``."""
    return float(geodesic_angle(plan.compose(R_s), R_g))
