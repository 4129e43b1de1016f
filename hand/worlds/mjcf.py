"""The Model Q and a grasped object as MuJoCo MJCF, generated from the hand's parameter files.

Numbers come from two files and nowhere else: the hand's geometry, rotary range, actuators (ids, encoder ranges)
and servo current cap from ``hand/modelq_params.toml`` (through :func:`hand.modelq.description.load_description`),
and the physics the hand file does not hold (flexure springs, tendon routing, masses, servo gains, contact and
solver settings) from ``hand/worlds/physics_params.toml`` (:func:`load_physics_params`).

The generated model, in the hand frame of DESIGN.md (MuJoCo's world frame is the hand frame, so a body's world
pose is its ``T_hand_body``; gravity is ``[world] gravity_hand_m_s2``, +z for the paper's palm-down hand):

- ``palm``: a plate below z = 0 that the object can be squeezed against;
- ``rotary_disc``: a body on hinge ``rotary`` about hand z (range from the hand file), carrying the coupled pair;
- each finger ``<name>`` of the hand file: a base frame at ``base_xyz_m`` (local x toward the hand axis, local z
  along hand z), a proximal link leaning ``open_splay_deg`` outward, hinges ``<name>_proximal`` and
  ``<name>_distal`` about local y (positive = closing) with stiffness and damping standing for the flexures
  (rest = open), and a hinge ``<name>_abduction`` about local x at the base for the proximal flexure's
  out-of-plane compliance (the paper's pair "reconfigures passively, in and out of the grasping plane"),
  capsules for the links, the distal one of the fingertip's radius (``<name>_pad``, the pad with its friction),
  and a site ``<name>_tip`` at the pad centre;
- one spool per finger actuator (``spool_<id>``, a hinge carrying the servo's reflected inertia) and one fixed
  tendon per spool, ``tendon_<actuator name>``, of length ``sum(r_p q_p + r_d q_d) - n r_s theta_spool`` over
  the actuator's n fingers with a lower limit at 0: the inextensible tendon pulls only (a finger can be pushed
  further closed, slackening it, never opened past it). The coupled pair is one tendon over both fingers: the
  differential (equal tension, either finger free to stop on the object);
- position actuators on the spools and on the rotary (``gear`` = the rotary's gear ratio), named as the hand
  file names the actuators: control = servo shaft angle (rad, 0 = open; the rotary's 0 = centred), gain and
  damping from the physics file, force range the XM430-W350's torque at the configured current cap;
- ``object``: a free body in the object's model frame at the start pose, its collision geom the convex hull of
  the mesh (one hull: concave detail such as a duck's neck or a bunny's ears is filled in), mass and inertia
  from the mesh at ``[object] density_kg_m3`` (or scaled to ``mass_kg``), and a weld ``support`` (the
  experimenter's hand holding the object until the fingers take it; switched off by the world).
Fingers collide with the object only (not with each other or the palm); the object collides with the palm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from hand.driver import xm430
from hand.modelq.description import ActuatorSpec, FingerSpec, ModelQDescription
from hand.modelq.gaits import PAIR, ROTARY
from qgait.config import load_section
from qgait.errors import InputError
from synth_data.objects.mesh import ObjectModel

DEFAULT_PHYSICS_PATH = Path(__file__).resolve().parent / "physics_params.toml"


@dataclass(frozen=True)
class WorldSettings:
    """Gravity in the hand frame (m/s^2), integration step (s), solver iterations, friction-cone impratio and the
    no-slip solver's iterations (0 = off)."""

    gravity_hand_m_s2: tuple[float, float, float] = (0.0, 0.0, 9.81)
    timestep_s: float = 0.001
    solver_iterations: int = 60
    impratio: float = 10.0
    noslip_iterations: int = 10


@dataclass(frozen=True)
class FlexureSettings:
    """The flexure joints: proximal stiffness (N m/rad; distal = this / the hand file's ratio), damping (N m s/rad),
    armature (kg m^2), the open posture's outward lean (deg) and the joint ranges (deg, 0 = open); and the
    flexure's out-of-plane (abduction) spring, damper and range; the stiffness of the joints' range stops
    (MuJoCo solref time constant, s)."""

    proximal_stiffness_nm_rad: float = 0.10
    proximal_damping_nms_rad: float = 0.004
    distal_damping_nms_rad: float = 0.003
    joint_armature_kgm2: float = 2e-6
    open_splay_deg: float = 28.5
    proximal_range_deg: tuple[float, float] = (-10.0, 110.0)
    distal_range_deg: tuple[float, float] = (-10.0, 110.0)
    abduction_stiffness_nm_rad: float = 5.0
    abduction_damping_nms_rad: float = 0.004
    abduction_range_deg: tuple[float, float] = (-30.0, 30.0)
    range_timeconst_s: float = 0.005


@dataclass(frozen=True)
class LinkSettings:
    """Link masses (kg), the proximal capsule's radius (m), the height of the rotary disc's face (the coupled pair's
    finger bases) above the palm (m) and the palm plate (m)."""

    proximal_mass_kg: float = 0.020
    distal_mass_kg: float = 0.015
    proximal_radius_m: float = 0.007
    rotary_disc_height_m: float = 0.0
    palm_half_size_m: tuple[float, float] = (0.065, 0.065)
    palm_thickness_m: float = 0.012


@dataclass(frozen=True)
class TendonSettings:
    """Tendon moment arms at the joints and spool radii (m), and the tendon limit's time constant (s)."""

    proximal_moment_arm_m: float = 0.009
    distal_moment_arm_m: float = 0.004
    pair_spool_radius_m: float = 0.00218
    finger_spool_radius_m: float = 0.0034
    limit_timeconst_s: float = 0.005


@dataclass(frozen=True)
class ServoModel:
    """The XM430 as a position actuator: torque constant (N m/A), gains (N m/rad, N m s/rad), reflected
    armature (kg m^2) and the temperature it reports (C)."""

    torque_constant_nm_a: float = 1.78
    position_gain_nm_rad: float = 1.0
    velocity_gain_nms_rad: float = 0.13
    armature_kgm2: float = 0.004
    ambient_c: float = 35.0


@dataclass(frozen=True)
class ContactSettings:
    """Friction triples (sliding, torsional m, rolling m), contact dimensionality, solref time constant (s), solimp."""

    pad_friction: tuple[float, float, float] = (0.8, 0.0045, 0.0001)
    object_friction: tuple[float, float, float] = (0.8, 0.003, 0.0001)
    palm_friction: tuple[float, float, float] = (0.5, 0.003, 0.0001)
    condim: int = 4
    timeconst_s: float = 0.004
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)


@dataclass(frozen=True)
class ObjectSettings:
    """The object's density (kg/m^3), or its mass (kg) when positive."""

    density_kg_m3: float = 500.0
    mass_kg: float = 0.0


@dataclass(frozen=True)
class StartSettings:
    """Where the object starts: bounding-box centre height above the palm (m) and seeded noise (m, rad)."""

    grasp_height_m: float = 0.085
    pose_noise_m: float = 0.0
    pose_noise_rad: float = 0.0


@dataclass(frozen=True)
class ModeChecks:
    """What each mode must achieve on the twin, as fractions of its planned step (the mode table of
    :func:`hand.worlds.physics.mode_table`; read by the tests): per action for rot_x, rot_z, trans_y and trans_z
    toward the palm, and the part of a pushed roll left after the pusher withdraws."""

    rot_x_min_fraction: float = 0.5
    rot_x_kept_min_fraction: float = 0.7
    rot_z_min_fraction: float = 0.9
    trans_y_min_fraction: float = 0.3
    trans_z_min_fraction: float = 0.7


@dataclass(frozen=True)
class CheckSettings:
    """Settle-check period (s, simulated) and the drop test's margin (m)."""

    poll_period_s: float = 0.01
    drop_margin_m: float = 0.03


@dataclass(frozen=True)
class PhysicsParams:
    """Every number of the twin's physics (see ``hand/worlds/physics_params.toml`` for each one's note)."""

    world: WorldSettings = WorldSettings()
    flexure: FlexureSettings = FlexureSettings()
    links: LinkSettings = LinkSettings()
    tendon: TendonSettings = TendonSettings()
    servo: ServoModel = ServoModel()
    contact: ContactSettings = ContactSettings()
    object: ObjectSettings = ObjectSettings()
    start: StartSettings = StartSettings()
    mode_checks: ModeChecks = ModeChecks()
    checks: CheckSettings = CheckSettings()
    source: str = ""


def load_physics_params(path: str | Path | None = None) -> PhysicsParams:
    """Read the physics parameter file (default: hand/worlds/physics_params.toml); unknown keys or wrong types
    are an InputError naming the file, section and key."""
    path = Path(path) if path is not None else DEFAULT_PHYSICS_PATH
    sections = {f.name: f.default for f in fields(PhysicsParams) if f.name != "source"}
    sections = {name: load_section(path, name, default) for name, default in sections.items()}
    return PhysicsParams(**sections, source=str(path))


# ------------------------------------------------------------------------------------------------ names
def joint_name(finger: str, link: str) -> str:
    """The hinge of a finger's ``proximal`` or ``distal`` flexure."""
    return f"{finger}_{link}"


def pad_name(finger: str) -> str:
    """The fingertip pad geom (the distal link's capsule)."""
    return f"{finger}_pad"


def tip_site_name(finger: str) -> str:
    """The site at the pad's centre."""
    return f"{finger}_tip"


def spool_name(actuator_id: int) -> str:
    """The spool hinge of a finger actuator."""
    return f"spool_{actuator_id}"


def tendon_name(spec: ActuatorSpec) -> str:
    """The tendon wound by a finger actuator's spool."""
    return f"tendon_{spec.name}"


ROTARY_JOINT = "rotary"
OBJECT_BODY = "object"
OBJECT_GEOM = "object_hull"
SUPPORT_WELD = "support"
PALM_GEOM = "palm"


# ------------------------------------------------------------------------------------------ the object
@dataclass(frozen=True)
class ObjectBody:
    """The object as a rigid body in its model frame (m, kg): collision hull, mass, centre of mass, inertia
    about the centre of mass (3x3, model axes), and how the mass was found."""

    name: str
    hull_vertices: np.ndarray
    hull_faces: np.ndarray
    mass_kg: float
    com_m: np.ndarray
    inertia_kgm2: np.ndarray
    mass_from: str
    bbox_centre_m: np.ndarray


def object_body(model: ObjectModel, settings: ObjectSettings = ObjectSettings()) -> ObjectBody:
    """The rigid body of an object model: its convex hull for collisions, mass properties from the closed mesh
    (or from the hull if the mesh is not watertight) at the stated density, or scaled to the stated mass.

    Raises InputError for a mesh whose hull has no volume (flat or degenerate)."""
    mesh = trimesh.Trimesh(np.asarray(model.vertices, float), np.asarray(model.faces, int), process=True)
    try:
        hull = mesh.convex_hull
    except Exception as exc:  # qhull refuses flat or degenerate point sets
        raise InputError(f"{model.source or model.name}: no convex hull for the physics world ({exc}); "
                         "give a closed, non-flat mesh") from None
    if not hull.volume > 1e-12:
        raise InputError(f"{model.source or model.name}: the mesh's convex hull has no volume; "
                         "give a closed, non-flat mesh")
    solid, mass_from = (mesh, "mesh") if mesh.is_watertight and mesh.volume > 1e-12 else (hull, "convex hull")
    density = float(settings.density_kg_m3)
    volume = float(abs(solid.volume))
    mass = density * volume
    inertia = np.asarray(solid.moment_inertia, float) * density  # trimesh: about the centre of mass, density 1
    if mass <= 0.0 or not np.all(np.isfinite(inertia)):
        raise InputError(f"{model.source or model.name}: cannot compute the object's mass properties")
    how = f"{mass_from} volume {volume * 1e6:.1f} cm^3 at {density:g} kg/m^3"
    if settings.mass_kg > 0.0:
        inertia = inertia * (settings.mass_kg / mass)
        mass = float(settings.mass_kg)
        how = f"given mass, inertia of the {mass_from} at uniform density"
    v = np.asarray(model.vertices, float)
    return ObjectBody(model.name, np.asarray(hull.vertices, float), np.asarray(hull.faces, int), float(mass),
                      np.asarray(solid.center_mass, float), 0.5 * (inertia + inertia.T), how,
                      0.5 * (v.min(axis=0) + v.max(axis=0)))


def default_start_pose(body: ObjectBody, physics: PhysicsParams) -> np.ndarray:
    """T_hand_obj at the start: model axes along hand axes, bounding-box centre on the hand axis at
    ``[start] grasp_height_m`` above the palm."""
    T = np.eye(4)
    T[:3, 3] = np.array([0.0, 0.0, physics.start.grasp_height_m]) - body.bbox_centre_m
    return T


# ----------------------------------------------------------------------------------------- generation
def _f(values) -> str:
    """Numbers as an MJCF attribute string."""
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def _quat(R: np.ndarray) -> str:
    """A rotation matrix as MuJoCo's w x y z quaternion string."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return _f((w, x, y, z))


def finger_base_frame(finger: FingerSpec) -> np.ndarray:
    """Rotation of a finger's base frame in its parent (hand axes): local x toward the hand axis, z along hand z."""
    b = np.asarray(finger.base_xyz_m, float)
    radial = b[:2] / np.linalg.norm(b[:2])
    x = np.array([-radial[0], -radial[1], 0.0])
    z = np.array([0.0, 0.0, 1.0])
    return np.column_stack([x, np.cross(z, x), z])


def servo_torque_limit_nm(description: ModelQDescription, servo: ServoModel) -> float:
    """The XM430-W350's shaft torque at the configured current cap (N m), linear in current."""
    return description.servo.current_limit_a * servo.torque_constant_nm_a


def spool_span_rad(spec: ActuatorSpec) -> float:
    """A finger actuator's spool travel from open (0) to fully closed (1): its encoder range in radians."""
    return xm430.ticks_to_rad(spec.encoder_max - spec.encoder_min)


def spool_radius_m(actuator_id: int, tendon: TendonSettings) -> float:
    """The spool radius of a finger actuator (the coupled pair's or the individual fingers')."""
    return tendon.pair_spool_radius_m if actuator_id == PAIR else tendon.finger_spool_radius_m


def _finger_xml(finger: FingerSpec, description: ModelQDescription, physics: PhysicsParams, indent: str) -> str:
    """The body tree of one finger, its base at ``base_xyz_m`` in the parent body."""
    fl, ln, ct = physics.flexure, physics.links, physics.contact
    k_p = fl.proximal_stiffness_nm_rad
    k_d = k_p / finger.flexure_stiffness_ratio
    splay = math.radians(fl.open_splay_deg)
    lean = Rotation.from_rotvec([0.0, -splay, 0.0]).as_matrix()
    r_tip, L1, L2 = finger.fingertip_radius_m, finger.proximal_link_m, finger.distal_link_m
    pr, dr, ar = (tuple(math.radians(a) for a in r)
                  for r in (fl.proximal_range_deg, fl.distal_range_deg, fl.abduction_range_deg))
    pad_attrs = (f'friction="{_f(ct.pad_friction)}" condim="{ct.condim}" solref="{ct.timeconst_s:.9g} 1" '
                 f'solimp="{_f(ct.solimp)}" contype="2" conaffinity="1"')
    n = finger.name
    i = indent
    stop = f'solreflimit="{fl.range_timeconst_s:.9g} 1" solimplimit="{_f(ct.solimp)}"'
    return (
        f'{i}<body name="{n}_base" pos="{_f(finger.base_xyz_m)}" quat="{_quat(finger_base_frame(finger))}">\n'
        f'{i}  <body name="{n}_proximal_link" quat="{_quat(lean)}">\n'
        f'{i}    <joint name="{joint_name(n, "abduction")}" type="hinge" axis="1 0 0" range="{_f(ar)}" '
        f'stiffness="{fl.abduction_stiffness_nm_rad:.9g}" springref="0" damping="{fl.abduction_damping_nms_rad:.9g}" '
        f'armature="{fl.joint_armature_kgm2:.9g}" {stop}/>\n'
        f'{i}    <joint name="{joint_name(n, "proximal")}" type="hinge" axis="0 1 0" range="{_f(pr)}" '
        f'stiffness="{k_p:.9g}" springref="0" damping="{fl.proximal_damping_nms_rad:.9g}" '
        f'armature="{fl.joint_armature_kgm2:.9g}" {stop}/>\n'
        f'{i}    <geom name="{n}_proximal" type="capsule" fromto="0 0 0 0 0 {L1:.9g}" '
        f'size="{ln.proximal_radius_m:.9g}" mass="{ln.proximal_mass_kg:.9g}" {pad_attrs}/>\n'
        f'{i}    <body name="{n}_distal_link" pos="0 0 {L1:.9g}">\n'
        f'{i}      <joint name="{joint_name(n, "distal")}" type="hinge" axis="0 1 0" range="{_f(dr)}" '
        f'stiffness="{k_d:.9g}" springref="0" damping="{fl.distal_damping_nms_rad:.9g}" '
        f'armature="{fl.joint_armature_kgm2:.9g}" {stop}/>\n'
        f'{i}      <geom name="{pad_name(n)}" type="capsule" fromto="0 0 0 0 0 {L2 - r_tip:.9g}" '
        f'size="{r_tip:.9g}" mass="{ln.distal_mass_kg:.9g}" {pad_attrs}/>\n'
        f'{i}      <site name="{tip_site_name(n)}" pos="0 0 {L2 - r_tip:.9g}" size="{r_tip:.9g}"/>\n'
        f'{i}    </body>\n'
        f'{i}  </body>\n'
        f'{i}</body>\n'
    )


def build_mjcf(description: ModelQDescription, physics: PhysicsParams, body: ObjectBody,
               T_hand_obj0: np.ndarray) -> str:
    """The MJCF text of the Model Q holding ``body`` at ``T_hand_obj0`` (see the module docstring)."""
    T0 = np.asarray(T_hand_obj0, float)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise ValueError(f"build_mjcf: T_hand_obj0 must be a finite 4x4 pose, got shape {T0.shape}")
    w, ln, tn, sv, ct = physics.world, physics.links, physics.tendon, physics.servo, physics.contact
    tau = servo_torque_limit_nm(description, sv)
    gear = description.rotary_gear_ratio
    lo, hi = description.rotary_range_rad
    on_disc = [f for f in description.fingers if f.actuator == PAIR]
    on_palm = [f for f in description.fingers if f.actuator != PAIR]
    spools = sorted({f.actuator for f in description.fingers})
    solref = f"{ct.timeconst_s:.9g} 1"
    inertia = body.inertia_kgm2
    full = _f((inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]))
    hx, hy = ln.palm_half_size_m
    disc_half = max(0.002, 0.5 * ln.rotary_disc_height_m)  # the disc reaches down to the palm
    parts = [
        f'<mujoco model={quoteattr("modelq_" + body.name)}>\n',
        '  <compiler angle="radian" autolimits="true"/>\n',
        f'  <option timestep="{w.timestep_s:.9g}" gravity="{_f(w.gravity_hand_m_s2)}" '
        f'iterations="{w.solver_iterations}" impratio="{w.impratio:.9g}" cone="elliptic" '
        'integrator="implicitfast" '
        f'noslip_iterations="{w.noslip_iterations}"/>\n',
        '  <asset>\n',
        f'    <mesh name="{OBJECT_GEOM}" vertex="{_f(body.hull_vertices)}" face="{_f(body.hull_faces.astype(float))}" '
        'inertia="convex"/>\n',
        '  </asset>\n',
        '  <worldbody>\n',
        f'    <geom name="{PALM_GEOM}" type="box" pos="0 0 {-ln.palm_thickness_m / 2:.9g}" '
        f'size="{hx:.9g} {hy:.9g} {ln.palm_thickness_m / 2:.9g}" friction="{_f(ct.palm_friction)}" '
        f'condim="{ct.condim}" solref="{solref}" solimp="{_f(ct.solimp)}" contype="4" conaffinity="1"/>\n',
        f'    <body name="rotary_disc" pos="0 0 {ln.rotary_disc_height_m:.9g}">\n',
        f'      <joint name="{ROTARY_JOINT}" type="hinge" axis="0 0 1" range="{lo:.9g} {hi:.9g}" '
        f'armature="{sv.armature_kgm2 * gear ** 2:.9g}" damping="0.001"/>\n',
        f'      <geom name="rotary_disc" type="cylinder" pos="0 0 {0.002 - disc_half:.9g}" '
        f'size="0.045 {disc_half:.9g}" mass="0.05" '
        'contype="0" conaffinity="0"/>\n',
    ]
    parts += [_finger_xml(f, description, physics, "      ") for f in on_disc]
    parts.append('    </body>\n')
    parts += [_finger_xml(f, description, physics, "    ") for f in on_palm]
    for a in spools:
        parts.append(f'    <body name="{spool_name(a)}_body" pos="0 0 -0.03">\n'
                     f'      <joint name="{spool_name(a)}" type="hinge" axis="0 0 1" '
                     f'armature="{sv.armature_kgm2:.9g}"/>\n'
                     '      <inertial pos="0 0 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>\n'
                     '    </body>\n')
    parts += [
        f'    <body name="{OBJECT_BODY}" pos="{_f(T0[:3, 3])}" quat="{_quat(T0[:3, :3])}">\n',
        '      <freejoint name="object_free"/>\n',
        f'      <inertial pos="{_f(body.com_m)}" mass="{body.mass_kg:.9g}" fullinertia="{full}"/>\n',
        f'      <geom name="{OBJECT_GEOM}" type="mesh" mesh="{OBJECT_GEOM}" friction="{_f(ct.object_friction)}" '
        f'condim="{ct.condim}" solref="{solref}" solimp="{_f(ct.solimp)}" contype="1" conaffinity="7" '
        'group="1"/>\n',
        '    </body>\n',
        '  </worldbody>\n',
        '  <tendon>\n',
    ]
    for a in spools:
        spec = description.actuators[a]
        fingers = [f for f in description.fingers if f.actuator == a]
        r_s = spool_radius_m(a, tn)
        parts.append(f'    <fixed name="{tendon_name(spec)}" limited="true" range="0 1" '
                     f'solreflimit="{tn.limit_timeconst_s:.9g} 1" solimplimit="{_f(ct.solimp)}">\n')
        for f in fingers:
            for link, arm in (("proximal", tn.proximal_moment_arm_m), ("distal", tn.distal_moment_arm_m)):
                parts.append(f'      <joint joint="{joint_name(f.name, link)}" coef="{arm:.9g}"/>\n')
        parts.append(f'      <joint joint="{spool_name(a)}" coef="{-len(fingers) * r_s:.9g}"/>\n    </fixed>\n')
    parts += ['  </tendon>\n', '  <equality>\n',
              f'    <weld name="{SUPPORT_WELD}" body1="{OBJECT_BODY}" active="true" solref="0.02 1"/>\n',
              '  </equality>\n', '  <actuator>\n']
    for a, spec in sorted(description.actuators.items()):
        if a == ROTARY:
            target, g = f'joint="{ROTARY_JOINT}"', gear
            rng = (gear * lo, gear * hi)
        else:
            target, g = f'joint="{spool_name(a)}"', 1.0
            rng = (0.0, spool_span_rad(spec))
        parts.append(f'    <position name="{spec.name}" {target} gear="{g:.9g}" kp="{sv.position_gain_nm_rad:.9g}" '
                     f'kv="{sv.velocity_gain_nms_rad:.9g}" ctrlrange="{_f(rng)}" forcerange="{-tau:.9g} {tau:.9g}"/>\n')
    parts += ['  </actuator>\n', '</mujoco>\n']
    return "".join(parts)
