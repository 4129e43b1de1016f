"""The MuJoCo twin (hand.worlds.mjcf, hand.worlds.physics): the generated model against the parameter files, and
the world as a HandBackend driven by the gait library (grasp, hold, drop, rotary, overload, determinism).

Numbers of the hand are read from hand/modelq_params.toml and hand/worlds/physics_params.toml in the tests, never
copied. Every duration here is simulated time."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import tomllib
from scipy.spatial.transform import Rotation

mujoco = pytest.importorskip("mujoco")

from hand.modelq.description import DEFAULT_PARAMS_PATH  # noqa: E402
from hand.modelq.executor import ModelQ  # noqa: E402
from hand.modelq.gaits import PAIR, ROTARY  # noqa: E402
from hand.worlds.mjcf import DEFAULT_PHYSICS_PATH  # noqa: E402
from hand.worlds.physics import PhysicsWorld  # noqa: E402
from synth_data.objects.mesh import load_model  # noqa: E402

DUCK = Path("/work/shared/meshes/lm_duck/duck.ply")


class Action:
    def __init__(self, mode: str, step: float) -> None:
        self.mode, self.step = mode, step


def hand_file() -> dict:
    with open(DEFAULT_PARAMS_PATH, "rb") as f:
        return tomllib.load(f)


def physics_file() -> dict:
    with open(DEFAULT_PHYSICS_PATH, "rb") as f:
        return tomllib.load(f)


def grasped(obj="cube", **kw) -> tuple[PhysicsWorld, ModelQ]:
    world = PhysicsWorld(obj, **kw)
    hand = ModelQ(world, world.description, settle=False)
    result = hand.grasp()
    assert result.unreached == ()
    return world, hand


def yaw_of(T: np.ndarray) -> float:
    return float(Rotation.from_matrix(T[:3, :3]).as_euler("xyz")[2])


def test_mjcf_compiles_for_the_cube():
    world = PhysicsWorld("cube")
    assert world.model.nu == len(hand_file()["actuators"])
    assert world.model.ntendon == len({f["actuator"] for f in hand_file()["fingers"]})
    # the cube (procedural, 50 mm by its own model) weighs its hull volume at the stated density
    extents = load_model("cube").extents
    assert world.body.mass_kg == pytest.approx(np.prod(extents) * physics_file()["object"]["density_kg_m3"])


@pytest.mark.skipif(not DUCK.exists(), reason="the LM duck mesh is not on this machine")
def test_mjcf_compiles_for_a_mesh_object_in_mm():
    duck = load_model(DUCK, units="mm")
    world = PhysicsWorld(duck)
    assert world.model.geom("object_hull").type == mujoco.mjtGeom.mjGEOM_MESH
    assert 0.0 < world.body.mass_kg < 1.0
    # the hull's vertices sit where the mesh's are, in the object's model frame (metres)
    assert world.body.hull_vertices.min(axis=0) == pytest.approx(duck.vertices.min(axis=0), abs=1e-6)
    world.step(0.05)
    assert np.all(np.isfinite(world.object_pose()))


def test_generated_geometry_is_the_parameter_files():
    hand, phys = hand_file(), physics_file()
    world = PhysicsWorld("cube")
    m, d = world.model, world.data
    mujoco.mj_forward(m, d)
    finger = hand["finger"]
    for f in hand["fingers"]:
        n = f["name"]
        lift = phys["links"]["rotary_disc_height_m"] if f["actuator"] == PAIR else 0.0  # the pair on the disc
        assert d.body(f"{n}_base").xpos == pytest.approx(np.add(f["base_xyz_m"], [0.0, 0.0, lift]), abs=1e-9)
        prox = d.xanchor[m.joint(f"{n}_proximal").id]
        dist = d.xanchor[m.joint(f"{n}_distal").id]
        assert np.linalg.norm(dist - prox) == pytest.approx(finger["proximal_link_m"], abs=1e-9)
        pad = m.geom(f"{n}_pad")
        r, half = pad.size[0], pad.size[1]
        assert r == pytest.approx(finger["fingertip_radius_m"])
        assert 2 * half + r == pytest.approx(finger["distal_link_m"])  # distal joint to the pad's far end
        kp, kd = m.jnt_stiffness[m.joint(f"{n}_proximal").id], m.jnt_stiffness[m.joint(f"{n}_distal").id]
        assert kp == pytest.approx(phys["flexure"]["proximal_stiffness_nm_rad"])
        assert kp / kd == pytest.approx(finger["flexure_stiffness_ratio"])
    lo, hi = m.jnt_range[m.joint("rotary").id]
    assert (lo, hi) == pytest.approx((math.radians(hand["rotary"]["min_deg"]), math.radians(hand["rotary"]["max_deg"])))
    cap_nm = hand["servo"]["current_limit_fraction"] * 2.3 * phys["servo"]["torque_constant_nm_a"]
    for a in hand["actuators"]:
        act = m.actuator(a["name"])
        assert act.forcerange == pytest.approx((-cap_nm, cap_nm))
        if a["id"] != ROTARY:
            span = (a["encoder_max"] - a["encoder_min"]) * 2 * math.pi / 4096
            assert act.ctrlrange == pytest.approx((0.0, span))
    assert m.opt.gravity == pytest.approx(phys["world"]["gravity_hand_m_s2"])


def test_the_pair_is_one_tendon_over_both_fingers():
    hand = hand_file()
    world = PhysicsWorld("cube")
    m = world.model
    pair = next(a["name"] for a in hand["actuators"] if a["id"] == PAIR)
    t = m.tendon(f"tendon_{pair}")
    adr, num = int(m.tendon_adr[t.id]), int(m.tendon_num[t.id])
    joints = {m.joint(int(m.wrap_objid[adr + k])).name for k in range(num)}
    pair_fingers = [f["name"] for f in hand["fingers"] if f["actuator"] == PAIR]
    assert len(pair_fingers) == 2
    assert joints == {f"{n}_{j}" for n in pair_fingers for j in ("proximal", "distal")} | {f"spool_{PAIR}"}


def test_a_grasp_holds_the_cube_against_gravity():
    world, _ = grasped()
    assert not world.supported  # the experimenter let go once the pair touched it
    T0 = world.object_pose()
    world.advance(3.0)
    T1 = world.object_pose()
    assert not world.dropped()
    assert np.linalg.norm(T1[:3, 3] - T0[:3, 3]) < 0.003
    assert world.finger_posture().touching >= {f["name"] for f in hand_file()["fingers"] if f["actuator"] == PAIR}
    links = world.link_poses()
    for f in hand_file()["fingers"]:  # each distal link starts one proximal link length from its proximal one
        gap = links[f"{f['name']}_distal_link"][:3, 3] - links[f"{f['name']}_proximal_link"][:3, 3]
        assert np.linalg.norm(gap) == pytest.approx(hand_file()["finger"]["proximal_link_m"], abs=1e-6)


def test_opening_the_hand_drops_the_cube():
    world, hand = grasped()
    assert not world.dropped()
    hand.open()
    world.advance(1.0)
    assert world.dropped()
    assert world.object_pose()[2, 3] > 0.2  # it fell away from the palm (gravity is +z for the palm-down hand)


def test_a_rotary_command_turns_the_grasped_cube_about_hand_z():
    world, hand = grasped()
    yaw0 = yaw_of(world.object_pose())
    step = 0.5
    hand.mode_action(Action("rot_z", step))
    world.advance(0.5)
    turned = yaw_of(world.object_pose()) - yaw0
    rotary = world.finger_posture().rotary_rad
    assert turned == pytest.approx(step, abs=0.05)
    assert turned == pytest.approx(rotary, abs=0.02)  # the pair carries the cube with the disc
    assert not world.dropped()


def roll_of(T: np.ndarray) -> float:
    return float(Rotation.from_matrix(T[:3, :3]).as_euler("xyz")[0])


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_rot_x_push_rolls_the_held_cube_about_hand_x_the_planned_way(sign):
    # the pushing finger meets the cube nearer the palm than the pair's grip axis (the rotary disc lifts the pair),
    # so its push turns the cube about x, the sign the gait library plans, by a good part of the step
    world, hand = grasped()
    world.advance(0.3)
    T0 = world.object_pose()
    for _ in range(3):
        hand.mode_action(Action("rot_x", sign * 0.2))
    world.advance(0.3)
    T1 = world.object_pose()
    rv = Rotation.from_matrix(T1[:3, :3] @ T0[:3, :3].T).as_rotvec()
    assert sign * rv[0] > 0.4 * 0.6  # more than 40 % of the three steps (0.6 rad) ...
    assert sign * rv[0] < 1.5 * 0.6  # ... and not wildly more
    assert abs(rv[1]) < 0.05 and abs(rv[2]) < 0.05  # about x only
    assert not world.dropped()


def test_the_pair_grips_farther_from_the_palm_than_fingers_3_and_4_touch():
    world, hand = grasped()
    world.advance(0.3)
    hand.mode_action(Action("rot_x", 0.05))  # finger rot_x_positive_finger engages and pushes a little
    tips = {f.name: f for f in world.finger_posture().fingers}
    pair = [f["name"] for f in hand_file()["fingers"] if f["actuator"] == PAIR]
    pusher = next(f["name"] for f in hand_file()["fingers"]
                  if f["actuator"] == hand_file()["gait"]["rot_x_positive_finger"])
    assert tips[pusher].contact_force_n > 0.0 and all(tips[n].contact_force_n > 0.0 for n in pair)
    lift = physics_file()["links"]["rotary_disc_height_m"]
    assert min(tips[n].tip_m[2] for n in pair) - tips[pusher].tip_m[2] > 0.5 * lift


def test_a_blocked_actuator_reaches_less_than_commanded_and_says_so():
    world, _ = grasped()
    cap = world.description.servo.current_limit_a
    world.send({PAIR: 1.0})
    assert world.wait_until_reached(5.0)  # it stalls on the cube: settled, as the driver decides it
    state = world.read_state()
    r = state.actuators[PAIR]
    assert r.normalized < 0.8
    spec = world.description.actuators[PAIR]
    assert abs(r.ticks - spec.to_ticks(1.0)) > 10 * world.description.servo.position_tolerance_ticks
    # at (or within 10 % of) the current cap: the position loop's torque for the ~1.5 rad left is near the cap
    assert 0.9 * cap <= r.current_a <= cap * 1.001


def test_present_position_comes_from_the_simulation_through_each_mapping():
    world = PhysicsWorld("cube")
    world.send({3: 0.3, 4: 0.3}, duration_s=1.0)
    world.step(0.5)
    mid = world.read_state()
    assert 0.05 < mid.normalized[3] < 0.25  # halfway through the ramp, not the target
    assert world.wait_until_reached(3.0)
    state = world.read_state()
    for a in (3, 4):
        spec = world.description.actuators[a]
        assert state.normalized[a] == pytest.approx(0.3, abs=0.01)
        assert state.actuators[a].ticks == pytest.approx(spec.to_ticks(state.normalized[a]), abs=1)
    # finger 4 is mirror-mounted (direction -1): closing lowers its ticks
    s4 = world.description.actuators[4]
    assert (state.actuators[4].ticks < s4.to_ticks(0.0)) == (s4.direction < 0)
    assert state.stamp_s == pytest.approx(world.sim_time_s)


def _run(seed: int, noise: bool) -> np.ndarray:
    import dataclasses

    from hand.worlds.mjcf import load_physics_params

    phys = load_physics_params()
    if noise:
        phys = dataclasses.replace(phys, start=dataclasses.replace(phys.start, pose_noise_m=0.001,
                                                                   pose_noise_rad=0.02))
    world, hand = grasped(seed=seed, physics=phys)
    hand.mode_action(Action("rot_z", 0.3))
    return np.concatenate([world.data.qpos.copy(), [world.sim_time_s]])


def test_the_same_seed_gives_the_same_run():
    assert np.array_equal(_run(3, noise=True), _run(3, noise=True))
    assert not np.array_equal(_run(3, noise=True), _run(4, noise=True))


# ------------------------------------------------------------------------------- the loop's physics world
def _clocked(seed=0):
    from control.loop.worlds import make_world
    from qgait.clock import SimClock

    clock = SimClock()
    return make_world("physics", load_model("cube"), clock, seed=seed), clock


def test_the_clocked_physics_world_runs_with_the_loop_clock_and_remembers_the_past():
    made, clock = _clocked()
    world = made.world
    assert not world.dropped() and not world.physics.supported  # grasped and settled, the experimenter let go
    t_mid = clock.now()
    T_mid = world.object_pose()
    clock.wait(0.5)  # holding: the simulation follows the clock
    assert abs((clock.now() - world.t0) - world.physics.sim_time_s) <= 1.0 / 120.0 + 1e-9
    np.testing.assert_allclose(world.pose_at(t_mid)[:3, 3], T_mid[:3, 3], atol=2e-3)
    posture = world.finger_posture()
    assert len(posture.reach) == 4 and all(r > 0 for r in posture.reach)
    touching = world.physics.finger_posture().touching
    assert touching  # the fingers that touch are about one bounding radius (the pad) from the centre
    assert min(posture.reach) < 1.6


def test_an_opened_hand_ends_the_closed_loop_dropped():
    from control.loop.runner import ClosedLoop, RunnerConfig

    made, clock = _clocked(seed=1)
    world = made.world
    loop = ClosedLoop(world, clock, RunnerConfig(tracker="gt"), gait_state=made.gait_state)
    world.send({a: 0.0 for a in world.description.actuators}, 0.05)  # the hand lets go
    T_goal = made.T0.copy()
    T_goal[:3, :3] = Rotation.from_euler("z", 40, degrees=True).as_matrix() @ T_goal[:3, :3]
    res = loop.run(T_goal)
    assert res.control.status == "dropped" and "left the hand" in res.control.reason
    assert res.control.n_actions >= 1 and world.dropped()


def test_a_drop_cuts_the_clocked_worlds_record_where_the_object_left_the_hand():
    made, clock = _clocked(seed=1)
    world = made.world
    world.send({a: 0.0 for a in world.description.actuators}, 0.05)  # the hand lets go
    clock.wait(1.5)
    assert world.dropped() and world.dropped_at_s is not None
    t_drop = world.dropped_at_s
    assert world.physics.object_pose()[2, 3] > world.object_pose()[2, 3] + 0.05  # the body fell on, the record not
    times = [t for t, _ in world.trajectory(60.0)]
    assert times[-1] <= t_drop + 1e-9
    margin = world.physics.physics.checks.drop_margin_m
    tips_z = max(f.tip_m[2] for f in world.physics.finger_posture().fingers)
    assert world.object_pose()[2, 3] < tips_z + 4 * margin + 0.1  # where it left the hand, not metres below
    np.testing.assert_allclose(world.pose_at(clock.now()), world.object_pose())


def test_a_small_object_not_yet_grasped_is_no_drop_and_the_settled_grasp_is_where_the_loop_starts():
    """Before the grasp the open pads of a 60 mm sphere are all beyond the drop margin: the clocked world watches
    for drops only once the hand holds the object, so the loop starts from the settled grasp, not from a drop."""
    from control.loop.worlds import make_world, physics_start_pose
    from qgait.clock import SimClock

    sphere = load_model("sphere")
    clock = SimClock()
    T_start = physics_start_pose(sphere, [0.0, 0.0, 0.0])
    made = make_world("physics", sphere, clock, seed=0, T0=T_start)
    assert made.world.watching_drops and not made.world.dropped()
    assert not np.allclose(made.T0[:3, 3], T_start[:3, 3], atol=1e-4)  # settled in the grasp, not the start pose
    np.testing.assert_allclose(made.T0, made.world.physics.object_pose())
    made.world.send({a: 0.0 for a in made.world.description.actuators}, 0.05)  # the hand lets go: now a drop
    clock.wait(1.5)
    assert made.world.dropped()


def test_perturb_moves_the_object_on_both_worlds():
    from control.loop.worlds import make_world, perturb
    from qgait.clock import SimClock

    made, clock = _clocked(seed=2)
    before = made.world.object_pose()
    perturb(made.world, np.array([0.1, 0.0, 0.0]), np.zeros(3))
    rv = Rotation.from_matrix(made.world.object_pose()[:3, :3] @ before[:3, :3].T).as_rotvec()
    np.testing.assert_allclose(rv, [0.1, 0, 0], atol=1e-6)
    clock2 = SimClock()
    T0 = np.eye(4)
    T0[2, 3] = 0.07
    kin = make_world("kinematic", load_model("cube"), clock2, T0=T0).world
    clock2.wait(0.1)
    perturb(kin, np.zeros(3), np.array([0.0, 0.0, 0.004]))
    assert kin.object_pose()[2, 3] == pytest.approx(0.074)
    clock2.wait(0.1)
    assert kin.pose_at(clock2.now())[2, 3] == pytest.approx(0.074)


def test_the_mode_table_measures_each_mode_from_the_simulated_pose():
    from hand.worlds.physics import MODE_TABLE_STEPS, mode_table

    rows = mode_table("cube", seeds=1, steps=1)
    assert [(r["mode"], math.copysign(1.0, r["planned"])) for r in rows] == [
        (m, s) for m in MODE_TABLE_STEPS for s in (1.0, -1.0)]
    by = {(r["mode"], r["planned"] > 0): r for r in rows}
    assert by[("rot_z", True)]["mean"] == pytest.approx(1.0, abs=0.05)  # the rotary carries the held cube
    assert by[("rot_x", True)]["mean"] > 0.0 and by[("rot_x", False)]["mean"] > 0.0  # the planned way round
    assert all(r["n"] == 1 and r["drops"] == 0 for r in rows)


@pytest.fixture(scope="module")
def cube_mode_table():
    from hand.worlds.physics import mode_table

    return {(r["mode"], r["planned"] > 0): r for r in mode_table("cube", seeds=1, steps=3)}


@pytest.mark.parametrize("mode,positive", [("rot_x", True), ("rot_x", False), ("rot_z", True), ("rot_z", False),
                                           ("trans_y", True), ("trans_y", False), ("trans_z", False)])
def test_each_mode_moves_the_cube_its_planned_way_by_the_stated_fraction(cube_mode_table, mode, positive):
    # the object's own motion (simulated pose) per action, as a fraction of the planned step, at least what
    # [mode_checks] of the physics file states; the twin before the tendon and pad changes gave here rot_x 0.35
    # (its withdrawn pushes kept 0.38 and 0.54 of their roll) and trans_z 0.03, so this fails on it
    checks = physics_file()["mode_checks"]
    row = cube_mode_table[(mode, positive)]
    assert row["drops"] == 0 and row["n"] == 3
    assert row["mean"] >= checks[f"{mode}_min_fraction"]
    assert row["min"] > 0.0  # every action the planned way round
    if mode == "rot_x":  # a push's roll stays when the pusher withdraws (the next mode's first move)
        assert row["kept"] >= checks["rot_x_kept_min_fraction"]


@pytest.mark.xfail(strict=True, reason="known shortfall: trans_z away from the palm starts at squeeze 0 with a "
                   "regrasp at the full squeeze stroke, which on the twin draws the cube toward the palm by more than "
                   "the relax that follows lets it out (README, physics twin)")
def test_trans_z_away_from_the_palm_moves_the_cube_away(cube_mode_table):
    row = cube_mode_table[("trans_z", True)]
    assert row["mean"] >= physics_file()["mode_checks"]["trans_z_min_fraction"]


def test_the_mode_table_cli_refuses_zero_seeds(capsys):
    from hand.worlds.physics import main
    from qgait.errors import run_cli

    assert run_cli(main, ["--modes", "--seeds", "0"]) == 2
    assert "error:" in capsys.readouterr().err
