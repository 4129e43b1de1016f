"""ModelQDescription.within_reach: where an object held by the Model Q of the parameter file can be."""

from __future__ import annotations

import numpy as np

from hand.modelq.description import load_description


def test_an_object_in_front_of_the_palm_between_the_fingers_is_within_reach() -> None:
    desc = load_description()
    f = desc.fingers[0]
    reach = f.proximal_link_m + f.distal_link_m
    assert desc.within_reach([0.0, 0.0, 0.5 * reach], 0.025)
    assert desc.within_reach([0.0, 0.0, 1e-4], 0.025)  # touching the palm


def test_behind_the_palm_or_beyond_every_fingertip_is_not() -> None:
    desc = load_description()
    radius = 0.025
    assert not desc.within_reach([0.0, 0.0, -0.025], radius)  # a lock on the palm itself: behind its face
    assert not desc.within_reach([0.0, 0.0, 0.0], radius)
    far = max(float(np.linalg.norm(f.base_xyz_m)) + f.proximal_link_m + f.distal_link_m + f.fingertip_radius_m
              for f in desc.fingers) + radius
    assert not desc.within_reach([0.0, 0.0, far + 0.01], radius)
    f = desc.fingers[0]
    edge = f.proximal_link_m + f.distal_link_m + f.fingertip_radius_m + radius
    base = np.asarray(f.base_xyz_m, float)
    assert desc.within_reach(base + [0.0, 0.0, edge - 1e-4], radius)  # just within the first finger's reach
