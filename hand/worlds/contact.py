"""The kinematic world's contact model: from the four actuators' normalized positions to which fingers touch the
object, how it moves between two actuator positions, and where the fingers are (pure functions).

It reads the same gait parameters the gait library plans with (hand/modelq_params.toml [gait]): the object is the
size those closures assume. With ``y`` the object's offset along hand y produced by fingers 3 and 4 (m),
finger 3's closure relative to the object is ``u3 + y / tip_travel_per_unit_m`` and finger 4's
``u4 - y / tip_travel_per_unit_m`` (+y moves the object toward finger 3).

- The pair touches when ``u1 >= pair_grasp``; finger 3 or 4 when its relative closure ``>= finger_contact``.
- Between two positions, with the pair touching before and after: the palm rotary turns the object by the
  rotary's angle; one of fingers 3/4 touching before and after, closing, while the other touches at neither rolls it
  about hand x by its tip travel over ``push_lever_arm_m`` (finger ``rot_x_positive_finger`` positive).
- Fingers 3 and 4 both touching before and after shift it along y by half their antagonistic tip travel and,
  with the pair touching too, squeeze it toward the palm by ``squeeze_z_per_unit_m`` per unit of common closure.
- A finger that touches after but not before (re)takes the object: a contact switch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hand.modelq.gaits import FINGER_3, FINGER_4, PAIR, ROTARY, GaitParams, normalized_to_rotary

#: normalized closure by which a finger may fall short of a contact closure and still touch
CONTACT_TOLERANCE = 1e-6


@dataclass(frozen=True)
class Contacts:
    """Which of the pair, finger 3 and finger 4 touch the object."""

    pair: bool
    finger_3: bool
    finger_4: bool

    def newly_touching(self, before: Contacts) -> bool:
        """Whether some finger touches now that did not before (a contact switch)."""
        return ((self.pair and not before.pair) or (self.finger_3 and not before.finger_3)
                or (self.finger_4 and not before.finger_4))


@dataclass(frozen=True)
class FingerPosture:
    """Where the hand is at one instant: palm rotary angle (rad), the signed object rotation (rad, about
    hand x) carried by the push of finger 3 and of finger 4, and each finger's reach in bounding radii
    (order: pair a, pair b, finger 3, finger 4; 1 = touching the object)."""

    rotary_rad: float
    push_rad: tuple[float, float]
    reach: tuple[float, float, float, float]

    def as_vector(self) -> np.ndarray:
        """The posture as 7 numbers (rotary, push 3, push 4, reach x 4), for interpolation."""
        return np.array([self.rotary_rad, *self.push_rad, *self.reach], float)

    @classmethod
    def from_vector(cls, v: np.ndarray) -> FingerPosture:
        """Inverse of :meth:`as_vector`."""
        return cls(float(v[0]), (float(v[1]), float(v[2])), (float(v[3]), float(v[4]), float(v[5]), float(v[6])))


def relative_closures(u: dict[int, float], y_m: float, params: GaitParams) -> tuple[float, float]:
    """Closures of fingers 3 and 4 relative to an object offset by ``y_m`` (m) along hand y."""
    dy = y_m / params.tip_travel_per_unit_m
    return u[FINGER_3] + dy, u[FINGER_4] - dy


def contacts_of(u: dict[int, float], y_m: float, params: GaitParams) -> Contacts:
    """Which fingers touch the object at actuator positions ``u`` (normalized) and object offset ``y_m`` (m)."""
    r3, r4 = relative_closures(u, y_m, params)
    touch = params.finger_contact - CONTACT_TOLERANCE
    return Contacts(u[PAIR] >= params.pair_grasp - CONTACT_TOLERANCE, r3 >= touch, r4 >= touch)


def object_motion(u_a: dict[int, float], u_b: dict[int, float], y_m: float,
                  params: GaitParams) -> tuple[np.ndarray, Contacts, Contacts]:
    """The object's kinematic motion from actuator positions ``u_a`` to ``u_b`` (module docstring), with the
    object offset ``y_m`` (m) at ``u_a``: (rot x rad, rot z rad, trans y m, trans z m) and the contacts before
    and after."""
    tip = params.tip_travel_per_unit_m
    d = {i: u_b[i] - u_a[i] for i in u_a}
    before = contacts_of(u_a, y_m, params)
    dy = 0.0
    if before.finger_3 and before.finger_4:
        dy_both = tip * (d[FINGER_4] - d[FINGER_3]) / 2.0
        after_both = contacts_of(u_b, y_m + dy_both, params)
        if after_both.finger_3 and after_both.finger_4:
            dy = dy_both
    after = contacts_of(u_b, y_m + dy, params)
    m = np.zeros(4)
    pair = before.pair and after.pair
    if pair:
        m[1] = normalized_to_rotary(u_b[ROTARY], params) - normalized_to_rotary(u_a[ROTARY], params)
    both = before.finger_3 and before.finger_4 and after.finger_3 and after.finger_4
    if both:
        m[2] = dy
        if pair:
            squeeze = (d[PAIR] + (d[FINGER_3] + d[FINGER_4]) / 2.0) / 2.0
            m[3] = -params.squeeze_z_per_unit_m * squeeze
    elif pair:
        for finger, touching, other_touching in (
                (FINGER_3, (before.finger_3, after.finger_3), (before.finger_4, after.finger_4)),
                (FINGER_4, (before.finger_4, after.finger_4), (before.finger_3, after.finger_3))):
            if all(touching) and not any(other_touching) and d[finger] > 0.0:  # a pad pushes, it cannot pull
                sign = 1.0 if finger == params.rot_x_positive_finger else -1.0
                m[0] = sign * d[finger] * tip / params.push_lever_arm_m
    return m, before, after


def _reach(u: float, clear: float, touch: float, touching: bool, release_factor: float,
           open_factor: float) -> float:
    """A finger's pad distance in bounding radii: 1 touching; from ``open_factor`` at closure 0 through
    ``release_factor`` at ``clear`` to 1 at ``touch``, linearly."""
    if touching:
        return 1.0
    return float(np.interp(u, [0.0, clear, touch], [open_factor, release_factor, 1.0]))


def posture_of(u: dict[int, float], y_m: float, params: GaitParams, release_factor: float,
               open_factor: float) -> FingerPosture:
    """The finger posture at actuator positions ``u`` with the object offset ``y_m`` (m): a pushing finger is one
    of fingers 3/4 touching while the other does not."""
    c = contacts_of(u, y_m, params)
    r3, r4 = relative_closures(u, y_m, params)
    push = [0.0, 0.0]
    for j, (finger, touching, other, r) in enumerate(((FINGER_3, c.finger_3, c.finger_4, r3),
                                                        (FINGER_4, c.finger_4, c.finger_3, r4))):
        if touching and not other:
            sign = 1.0 if finger == params.rot_x_positive_finger else -1.0
            travel = max(0.0, r - params.finger_contact) * params.tip_travel_per_unit_m
            push[j] = sign * travel / params.push_lever_arm_m
    pair = _reach(u[PAIR], params.pair_clear, params.pair_grasp, c.pair, release_factor, open_factor)
    f3 = _reach(u[FINGER_3], params.finger_clear, params.finger_contact, c.finger_3, release_factor, open_factor)
    f4 = _reach(u[FINGER_4], params.finger_clear, params.finger_contact, c.finger_4, release_factor, open_factor)
    return FingerPosture(normalized_to_rotary(u[ROTARY], params), (push[0], push[1]), (pair, pair, f3, f4))
