"""The MuJoCo physics world: the Model Q twin of :mod:`hand.worlds.mjcf` behind the HandBackend port.

    world = PhysicsWorld("cube", seed=7)            # an object name or mesh path, or an ObjectModel
    hand = ModelQ(world, settle=False)              # the same executor and gait library as on the real bus
    hand.grasp(); hand.mode_action(action)          # targets in; the simulation steps while ModelQ waits
    world.read_state()                              # Present Position / Current from the simulated servos
    world.object_pose()                             # T_hand_obj (4x4, m), from the simulation

The servos behave like XM430s in current-based position mode: :meth:`PhysicsWorld.send` sets each goal and the
servo's reference ramps to it over the waypoint's planned duration (or at the actuator's ``max_speed_rad_s``
when none is given, as a profile velocity would), the position loop's torque saturates at the configured
current cap, and Present Position is read from the simulated spool (or rotary) angle through each actuator's
encoder mapping, never copied from the goal. :meth:`wait_until_reached` steps simulated time until every servo
is within ``position_tolerance_ticks`` of its goal or has stalled (moved at most ``stall_ticks`` over
``stall_time_s``: a finger stopped by the object), as the Dynamixel driver decides it; it returns False at the
timeout. The driver's overload guard (hold the servo above the overload current) is the driver's, not the
servo's, and is not modelled here.

The object starts held by the experimenter (the model's ``support`` weld) at its start pose; the support is
withdrawn at the first settled wait in which an opposing pair of fingers (the coupled pair, or fingers 3 and 4)
touches the object, or by :meth:`release_support`. Time moves only through :meth:`step`,
:meth:`wait_until_reached` and :meth:`advance`. The simulation is deterministic: the seed draws only the start
pose noise of ``[start]`` in the physics file, and the same seed, object and commands give the same run.

The closed loop (control.loop.worlds.ClockedPhysicsWorld) steps this world from its simulated clock instead: the
camera frames and ObjectControl's waits let simulated time pass, and :meth:`wait_until_reached` takes the clock's
wait as its ``step``.

``python -m hand.worlds.physics --bench`` measures the speed (simulated seconds per wall-clock second) on a
grasp, rotary turns and a regrasp of the cube.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from hand.driver import xm430
from hand.modelq.backend import ActuatorReading, HandState
from hand.modelq.description import ModelQDescription, load_description
from hand.modelq.gaits import FINGER_3, FINGER_4, PAIR, ROTARY
from hand.worlds.mjcf import (
    OBJECT_BODY,
    OBJECT_GEOM,
    ROTARY_JOINT,
    SUPPORT_WELD,
    ObjectBody,
    PhysicsParams,
    build_mjcf,
    default_start_pose,
    joint_name,
    load_physics_params,
    object_body,
    pad_name,
    spool_name,
    spool_span_rad,
    tip_site_name,
)
from qgait.errors import InputError, run_cli
from synth_data.objects.mesh import ObjectModel, load_model


@dataclass(frozen=True)
class FingerState:
    """One finger now: flexure angles (rad, 0 = open, + closing), pad centre in the hand frame (m), and the
    normal force (N) its pad presses on the object with (0 = not touching)."""

    name: str
    proximal_rad: float
    distal_rad: float
    tip_m: np.ndarray
    contact_force_n: float


@dataclass(frozen=True)
class HandPosture:
    """Where the hand is now: palm rotary angle (rad) and each finger (hand file order)."""

    rotary_rad: float
    fingers: tuple[FingerState, ...]

    @property
    def touching(self) -> frozenset[str]:
        """Names of the fingers whose pads touch the object."""
        return frozenset(f.name for f in self.fingers if f.contact_force_n > 0.0)


@dataclass
class _Ramp:
    """A servo reference moving linearly from ``start`` to ``goal`` (shaft rad) between t0 and t1 (s)."""

    start: float
    goal: float
    t0: float
    t1: float

    def at(self, t: float) -> float:
        if t >= self.t1 or self.t1 <= self.t0:
            return self.goal
        s = max(0.0, (t - self.t0) / (self.t1 - self.t0))
        return self.start + s * (self.goal - self.start)


class PhysicsWorld:
    """The MuJoCo twin of the Model Q holding one object, as a HandBackend (see the module docstring)."""

    def __init__(self, obj: ObjectModel | str | Path = "cube", T_hand_obj0: np.ndarray | None = None,
                 seed: int | np.random.Generator = 0, description: ModelQDescription | None = None,
                 physics: PhysicsParams | None = None, support: bool = True) -> None:
        self.description = description if description is not None else load_description()
        self.physics = physics if physics is not None else load_physics_params()
        model = obj if isinstance(obj, ObjectModel) else load_model(obj)
        self.body: ObjectBody = object_body(model, self.physics.object)
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        T0 = default_start_pose(self.body, self.physics) if T_hand_obj0 is None else np.asarray(T_hand_obj0, float)
        st = self.physics.start
        if st.pose_noise_m > 0.0 or st.pose_noise_rad > 0.0:
            T0 = T0.copy()
            centre = T0[:3, :3] @ self.body.bbox_centre_m + T0[:3, 3]
            R = Rotation.from_rotvec(rng.normal(0.0, st.pose_noise_rad, 3)).as_matrix() @ T0[:3, :3]
            T0[:3, :3] = R
            T0[:3, 3] = centre + rng.normal(0.0, st.pose_noise_m, 3) - R @ self.body.bbox_centre_m
        self.T_hand_obj0 = T0
        self.xml = build_mjcf(self.description, self.physics, self.body, T0)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._dt = float(m.opt.timestep)
        self._obj_body = m.body(OBJECT_BODY).id
        self._obj_geom = m.geom(OBJECT_GEOM).id
        self._weld = m.equality(SUPPORT_WELD).id
        self._act = {a: m.actuator(spec.name).id for a, spec in self.description.actuators.items()}
        self._qadr = {a: int(m.jnt_qposadr[m.joint(ROTARY_JOINT if a == ROTARY else spool_name(a)).id])
                      for a in self.description.actuators}
        self._gear = {a: float(m.actuator_gear[self._act[a], 0]) for a in self.description.actuators}
        self._fingers = [(f.name, int(m.jnt_qposadr[m.joint(joint_name(f.name, "proximal")).id]),
                          int(m.jnt_qposadr[m.joint(joint_name(f.name, "distal")).id]),
                          m.geom(pad_name(f.name)).id, m.site(tip_site_name(f.name)).id)
                         for f in self.description.fingers]
        self._finger_geoms = {m.geom(pad_name(f.name)).id: f.name for f in self.description.fingers}
        self._finger_geoms.update({m.geom(f"{f.name}_proximal").id: f.name for f in self.description.fingers})
        self.data.eq_active[self._weld] = 1 if support else 0
        self._supported = bool(support)
        self._ramps: dict[int, _Ramp] = {}
        for a in self.description.actuators:  # the hand starts open, the rotary centred (shaft angle 0)
            self._ramps[a] = _Ramp(0.0, 0.0, 0.0, 0.0)
        self._goals: dict[int, float] = {a: self._shaft_to_u(a, self._ramps[a].goal)
                                         for a in self.description.actuators}
        mujoco.mj_forward(m, self.data)

    # ------------------------------------------------------------------------------------ mappings
    def _u_to_shaft(self, a: int, u: float) -> float:
        """Normalized command (0 = open) to the servo's shaft angle of the model (rad)."""
        if a == ROTARY:
            lo, hi = self.description.rotary_range_rad
            return self.description.rotary_gear_ratio * (lo + u * (hi - lo))
        return u * spool_span_rad(self.description.actuators[a])

    def _shaft_to_u(self, a: int, shaft: float) -> float:
        """Inverse of :meth:`_u_to_shaft` (not clipped)."""
        if a == ROTARY:
            lo, hi = self.description.rotary_range_rad
            return (shaft / self.description.rotary_gear_ratio - lo) / (hi - lo)
        return shaft / spool_span_rad(self.description.actuators[a])

    def _ticks(self, a: int, u: float) -> int:
        """Encoder ticks of a normalized position through the actuator's mapping (not clipped to its range)."""
        spec = self.description.actuators[a]
        span = spec.encoder_max - spec.encoder_min
        t = spec.encoder_min + u * span if spec.direction > 0 else spec.encoder_max - u * span
        return int(round(min(max(t, 0.0), xm430.TICKS_PER_REV - 1)))

    def _shaft(self, a: int) -> float:
        """The simulated shaft angle of servo ``a`` now (rad)."""
        return self._gear[a] * float(self.data.qpos[self._qadr[a]])

    # ------------------------------------------------------------------------------------ the port
    def send(self, targets: dict[int, float], duration_s: float | None = None) -> None:
        """Command normalized goals (clipped to [0, 1], 0 = open) for some or all actuators; each servo's
        reference ramps there from where it is now over ``duration_s`` (simulated s), never faster than the
        actuator's ``max_speed_rad_s``."""
        t = self.sim_time_s
        for i, u in targets.items():
            a = int(i)
            if a not in self._ramps:
                raise ValueError(f"PhysicsWorld: unknown actuator id {a}; the hand has {sorted(self._ramps)}")
            if math.isnan(float(u)):
                raise ValueError(f"PhysicsWorld: normalized target of actuator {a} is NaN")
            u = min(max(float(u), 0.0), 1.0)
            start = self._ramps[a].at(t)
            goal = self._u_to_shaft(a, u)
            speed = self.description.actuators[a].max_speed_rad_s
            span = abs(goal - start) / speed if speed > 0 else 0.0
            self._ramps[a] = _Ramp(start, goal, t, t + max(span, float(duration_s or 0.0)))
            self._goals[a] = u

    def wait_until_reached(self, timeout_s: float, step: Callable[[float], None] | None = None) -> bool:
        """Step simulated time until every servo is at its goal (within the tolerance) or stalled; False when
        ``timeout_s`` (simulated) passes first. Withdraws the experimenter's support once the hand holds.
        ``step(seconds)`` lets time pass between the checks (default :meth:`step`; a clock that steps this world
        as it runs, control.loop.worlds)."""
        step = self.step if step is None else step
        s = self.description.servo
        poll = self.physics.checks.poll_period_s
        deadline = self.sim_time_s + max(0.0, float(timeout_s))
        anchor: dict[int, tuple[int, float]] = {}
        while True:
            state = self.read_state()
            settled = True
            for a, r in state.actuators.items():
                goal_ticks = self._ticks(a, self._goals[a])
                if abs(r.ticks - goal_ticks) <= s.position_tolerance_ticks and self.sim_time_s >= self._ramps[a].t1:
                    continue
                ticks0, t0 = anchor.get(a, (r.ticks, state.stamp_s))
                if abs(r.ticks - ticks0) > s.stall_ticks:
                    ticks0, t0 = r.ticks, state.stamp_s
                anchor[a] = (ticks0, t0)
                if state.stamp_s - t0 < s.stall_time_s:
                    settled = False
            if settled:
                self._maybe_release_support()
                return True
            if self.sim_time_s >= deadline - 1e-12:
                return False
            step(min(poll, max(deadline - self.sim_time_s, self._dt)))

    def read_state(self) -> HandState:
        """Each servo's Present Position (from the simulated shaft), Present Current (estimated: actuator
        torque / torque constant) and a constant temperature; ``stamp_s`` is simulated time."""
        kt = self.physics.servo.torque_constant_nm_a
        readings = {}
        for a in self.description.actuators:
            u = self._shaft_to_u(a, self._shaft(a))
            torque = float(self.data.actuator_force[self._act[a]])
            readings[a] = ActuatorReading(a, self._ticks(a, u), u, current_a=torque / kt,
                                          temperature_c=self.physics.servo.ambient_c)
        return HandState(readings, self.sim_time_s)

    # ------------------------------------------------------------------------------------ the world
    @property
    def sim_time_s(self) -> float:
        """Simulated time (s)."""
        return float(self.data.time)

    def step(self, seconds: float) -> None:
        """Advance the simulation by ``seconds`` (rounded to whole steps), servo references following their ramps."""
        self.step_n(max(1, int(round(float(seconds) / self._dt))))

    def step_to(self, t: float) -> None:
        """Advance the simulation to simulated time ``t`` (s; the nearest whole step; nothing if already there)."""
        n = int(round((float(t) - self.sim_time_s) / self._dt))
        if n > 0:
            self.step_n(n)

    def step_n(self, n: int) -> None:
        """Advance the simulation by ``n`` steps of the model's timestep."""
        m, d = self.model, self.data
        for _ in range(n):
            t = float(d.time) + self._dt
            for a, ramp in self._ramps.items():
                d.ctrl[self._act[a]] = ramp.at(t)
            mujoco.mj_step(m, d)

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` of simulated time pass with the goals unchanged (the hand holding)."""
        if seconds > 0:
            self.step(seconds)

    def object_pose(self) -> np.ndarray:
        """T_hand_obj (4x4, m): the object's model frame in the hand frame, from the simulation."""
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[self._obj_body].reshape(3, 3)
        T[:3, 3] = self.data.xpos[self._obj_body]
        return T

    def set_object_pose(self, T_hand_obj: np.ndarray) -> None:
        """Place the object at T_hand_obj at rest (a perturbation by the experimenter); the support weld, if on,
        is moved there too."""
        T = np.asarray(T_hand_obj, float)
        adr = int(self.model.jnt_qposadr[self.model.body_jntadr[self._obj_body]])
        vadr = int(self.model.jnt_dofadr[self.model.body_jntadr[self._obj_body]])
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        self.data.qpos[adr:adr + 7] = [*T[:3, 3], w, x, y, z]
        self.data.qvel[vadr:vadr + 6] = 0.0
        self._set_support_pose(T)
        mujoco.mj_forward(self.model, self.data)

    def _set_support_pose(self, T: np.ndarray) -> None:
        """Make the support weld hold the object at T (world = hand frame)."""
        # weld data: anchor (3), relpose pos (3), relpose quat (4), torquescale: body2 (world) in body1's frame
        Tinv = np.linalg.inv(T)
        xi, yi, zi, wi = Rotation.from_matrix(Tinv[:3, :3]).as_quat()
        eq = self.model.eq_data[self._weld]
        eq[3:6] = Tinv[:3, 3]
        eq[6:10] = [wi, xi, yi, zi]

    def hold_support(self) -> None:
        """The experimenter takes the object again, where it is now (the support weld on)."""
        self._set_support_pose(self.object_pose())
        self.data.eq_active[self._weld] = 1
        self._supported = True

    def release_support(self) -> None:
        """The experimenter lets go of the object (the support weld off)."""
        self.data.eq_active[self._weld] = 0
        self._supported = False

    @property
    def supported(self) -> bool:
        """Whether the experimenter still holds the object."""
        return self._supported

    def _maybe_release_support(self) -> None:
        """Withdraw the support once an opposing pair (the coupled pair, or fingers 3 and 4) touches the object."""
        if not self._supported:
            return
        touching = self.contact_forces()
        by_actuator: dict[int, list[str]] = {}
        for f in self.description.fingers:
            by_actuator.setdefault(f.actuator, []).append(f.name)
        pair_holds = all(touching.get(n, 0.0) > 0.0 for n in by_actuator.get(PAIR, []))
        sides_hold = all(touching.get(n, 0.0) > 0.0 for a in (FINGER_3, FINGER_4) for n in by_actuator.get(a, []))
        if pair_holds or sides_hold:
            self.release_support()

    def contact_forces(self) -> dict[str, float]:
        """Normal force (N) each finger presses on the object with (pads and proximal links), by finger name."""
        out = {f.name: 0.0 for f in self.description.fingers}
        d, m = self.data, self.model
        f6 = np.zeros(6)
        for k in range(d.ncon):
            c = d.contact[k]
            g1, g2 = int(c.geom1), int(c.geom2)
            if self._obj_geom not in (g1, g2):
                continue
            other = g2 if g1 == self._obj_geom else g1
            name = self._finger_geoms.get(other)
            if name is None:
                continue
            mujoco.mj_contactForce(m, d, k, f6)
            out[name] += abs(float(f6[0]))
        return out

    def finger_posture(self) -> HandPosture:
        """The palm rotary and every finger's flexure angles, pad centre and contact force, from the simulation."""
        forces = self.contact_forces()
        q = self.data.qpos
        fingers = tuple(FingerState(name, float(q[pa]), float(q[da]), self.data.site_xpos[site].copy(), forces[name])
                        for name, pa, da, _geom, site in self._fingers)
        rot = float(q[self._qadr[ROTARY]])
        return HandPosture(rot, fingers)

    def link_poses(self) -> dict[str, np.ndarray]:
        """T_hand_link (4x4, m) of every finger link body (``<finger>_proximal_link``, ``<finger>_distal_link``;
        local z along the link, from its joint) and of the ``rotary_disc``, for a camera that draws the fingers."""
        names = ["rotary_disc"] + [f"{f.name}_{link}_link" for f in self.description.fingers
                                   for link in ("proximal", "distal")]
        out = {}
        for n in names:
            b = self.model.body(n).id
            T = np.eye(4)
            T[:3, :3] = self.data.xmat[b].reshape(3, 3)
            T[:3, 3] = self.data.xpos[b]
            out[n] = T
        return out

    def dropped(self) -> bool:
        """Whether the object has left the hand: its centre beyond the farthest pad along hand z (away from the
        palm) by the drop margin, or farther than the margin from every pad's surface."""
        margin = self.physics.checks.drop_margin_m
        T = self.object_pose()
        centre = T[:3, :3] @ self.body.com_m + T[:3, 3]
        tips = np.array([self.data.site_xpos[site] for *_, site in self._fingers])
        if centre[2] > tips[:, 2].max() + margin:
            return True
        # distance from the object's hull to each pad: use the hull's radius about its centre of mass
        reach = float(np.linalg.norm(self.body.hull_vertices - self.body.com_m, axis=1).max())
        r_pad = min(f.fingertip_radius_m for f in self.description.fingers)
        gap = np.linalg.norm(tips - centre, axis=1) - reach - r_pad
        return bool(gap.min() > margin)


# ------------------------------------------------------------------------------------------- the bench
def bench(obj: str = "cube", seconds: float = 0.0, units: str | None = None) -> dict:
    """Speed of the twin (simulated s per wall s) on a scripted cube run: grasp, hold, rotary out and back,
    a hand-over to fingers 3+4 and back. Returns the figures as a dict."""
    from hand.modelq.executor import ModelQ

    world = PhysicsWorld(load_model(obj, units=units), seed=0)
    hand = ModelQ(world, world.description, settle=False)
    t0 = time.perf_counter()
    hand.grasp()
    world.advance(0.5)

    class _A:
        def __init__(self, mode: str, step: float) -> None:
            self.mode, self.step = mode, step

    for step in (0.6, -1.2, 0.6, 1.4):
        hand.mode_action(_A("rot_z", step))
    if seconds > 0:
        world.advance(seconds)
    wall = time.perf_counter() - t0
    return {"object": obj, "simulated_s": world.sim_time_s, "wall_s": wall,
            "sim_s_per_wall_s": world.sim_time_s / wall if wall > 0 else math.inf,
            "steps": int(round(world.sim_time_s / world._dt)), "timestep_s": world._dt,
            "dropped": world.dropped()}


#: the step of each mode in the mode table (rad for rotations, m for translations)
MODE_TABLE_STEPS = {"rot_x": math.radians(10.0), "rot_z": math.radians(10.0), "trans_y": 0.004, "trans_z": 0.004}


def mode_table(obj: str = "cube", seeds: int = 3, steps: int = 3, units: str | None = None,
               noise_m: float = 0.001, noise_rad: float = 0.02, physics_path: str | Path | None = None) -> list[dict]:
    """What each mode achieves on the twin: for every mode and sign, ``steps`` actions of MODE_TABLE_STEPS from a
    settled grasp, ``seeds`` start poses (seeded noise of ``noise_m`` / ``noise_rad`` per axis); the achieved motion
    of each action from the simulated object pose (rotation vector about the mode's hand axis, or the bounding-box
    centre's shift along it), as a fraction of the planned step. One row per mode and sign: planned step, fraction
    mean / sd / min over the actions, motion off the mode's axis (mm, mean) and drops. For rot_x also ``kept``: after
    the last push fingers 3 and 4 are moved clear (as the next rot_z, trans_z or regrasp does first) and the roll
    left then, as a fraction of the roll the pushes achieved (mean over the seeds; 1 = nothing unrolled), and the
    whole run's roll (pushes then withdrawal) as a fraction of everything planned, ``net``.
    ``physics_path``: another physics parameter file (default hand/worlds/physics_params.toml)."""
    import dataclasses

    from hand.modelq.executor import ModelQ
    from hand.modelq.gaits import CLEAR, plan_posture
    from hand.modelq.modes import MODE_AXIS, ModeAction

    model = load_model(obj, units=units)
    base = load_physics_params(physics_path)
    physics = dataclasses.replace(base, start=dataclasses.replace(base.start, pose_noise_m=noise_m,
                                                                  pose_noise_rad=noise_rad))
    rows = []
    for mode, step in MODE_TABLE_STEPS.items():
        axis = MODE_AXIS[mode]
        for sign in (1.0, -1.0):
            fractions, off_axis, drops, kept, net = [], [], 0, [], []
            for seed in range(seeds):
                world = PhysicsWorld(model, seed=seed, physics=physics)
                hand = ModelQ(world, world.description, settle=False)
                hand.grasp()
                world.advance(0.5)
                R_start = world.object_pose()[:3, :3]
                planned_total = 0.0
                for _ in range(steps):
                    T0 = world.object_pose()
                    c0 = T0[:3, :3] @ world.body.bbox_centre_m + T0[:3, 3]
                    result = hand.mode_action(ModeAction(mode, sign * step))
                    world.advance(0.3)
                    if world.dropped():
                        drops += 1
                        break
                    T1 = world.object_pose()
                    dc = T1[:3, :3] @ world.body.bbox_centre_m + T1[:3, 3] - c0
                    if mode.startswith("rot"):
                        achieved = Rotation.from_matrix(T1[:3, :3] @ T0[:3, :3].T).as_rotvec()[axis]
                        off = float(np.linalg.norm(dc))
                    else:
                        achieved = dc[axis]
                        off = float(np.linalg.norm(np.delete(dc, axis)))
                    fractions.append(float(achieved) / result.planned if abs(result.planned) > 1e-12 else math.nan)
                    off_axis.append(off * 1e3)
                    planned_total += result.planned
                else:
                    if mode == "rot_x" and abs(planned_total) > 1e-12:
                        pushed = Rotation.from_matrix(world.object_pose()[:3, :3] @ R_start.T).as_rotvec()[axis]
                        hand.execute(plan_posture(hand.state, world.description.gait, "fingers 3+4 clear",
                                                  finger_3=CLEAR, finger_4=CLEAR, push_finger=None, push_used_m=0.0),
                                     "release", 0.0)
                        world.advance(0.3)
                        left = Rotation.from_matrix(world.object_pose()[:3, :3] @ R_start.T).as_rotvec()[axis]
                        if abs(pushed) > 1e-9:
                            kept.append(float(left / pushed))
                        net.append(float(left / planned_total))
            f = np.array(fractions, float)
            rows.append({"object": obj, "mode": mode, "planned": sign * step, "n": int(f.size),
                         "mean": float(np.nanmean(f)) if f.size else math.nan,
                         "sd": float(np.nanstd(f)) if f.size else math.nan,
                         "min": float(np.nanmin(f)) if f.size else math.nan,
                         "off_axis_mm": float(np.mean(off_axis)) if off_axis else math.nan, "drops": drops,
                         "kept": float(np.mean(kept)) if kept else math.nan,
                         "net": float(np.mean(net)) if net else math.nan})
    return rows


def main(argv: list[str] | None = None) -> int:
    """``python -m hand.worlds.physics --bench [--object cube]``: print the twin's speed; ``--modes``: the mode
    table (what each mode achieves of its planned step)."""
    p = argparse.ArgumentParser(prog="python -m hand.worlds.physics", description=__doc__.split("\n\n")[0])
    p.add_argument("--bench", action="store_true", help="measure simulated seconds per wall-clock second")
    p.add_argument("--object", default="cube", help="builtin object name or mesh path (default: cube)")
    p.add_argument("--units", choices=("m", "cm", "mm"), default=None, help="the mesh file's units")
    p.add_argument("--hold-s", type=float, default=0.0, help="extra simulated seconds of holding in the bench")
    p.add_argument("--modes", action="store_true", help="the mode table: each mode's achieved fraction of its step")
    p.add_argument("--seeds", type=int, default=3, help="start poses of the mode table (default 3)")
    p.add_argument("--steps", type=int, default=3, help="actions per mode, sign and seed (default 3)")
    p.add_argument("--physics", default=None, help="physics parameter file (default: hand/worlds/physics_params.toml)")
    args = p.parse_args(argv)
    if args.modes:
        if args.seeds < 1 or args.steps < 1:
            raise InputError(f"--seeds {args.seeds} and --steps {args.steps} must be at least 1")
        if args.physics is not None and not Path(args.physics).is_file():
            raise InputError(f"--physics {args.physics}: no such file; give a physics parameter file (TOML)")
        print("| object | mode | planned step | achieved / planned: mean | sd | min | actions | off-axis motion (mm) "
              "| drops | rot_x kept after withdrawal | net |\n|---|---|---|---|---|---|---|---|---|---|---|")
        for r in mode_table(args.object, args.seeds, args.steps, args.units, physics_path=args.physics):
            unit = f"{math.degrees(r['planned']):+.0f} deg" if r["mode"].startswith("rot") else \
                f"{r['planned'] * 1e3:+.0f} mm"
            extra = f"{r['kept']:.2f} | {r['net']:.2f}" if r["mode"] == "rot_x" else " | "
            print(f"| {r['object']} | {r['mode']} | {unit} | {r['mean']:.2f} | {r['sd']:.2f} | {r['min']:.2f} | "
                  f"{r['n']} | {r['off_axis_mm']:.1f} | {r['drops']} | {extra} |", flush=True)
        return 0
    if not args.bench:
        p.print_help()
        return 0
    r = bench(args.object, args.hold_s, args.units)
    print(f"{r['object']}: {r['simulated_s']:.2f} s simulated in {r['wall_s']:.2f} s wall "
          f"= {r['sim_s_per_wall_s']:.2f} x real time ({r['steps']} steps of {r['timestep_s'] * 1000:g} ms); "
          f"dropped: {r['dropped']}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
