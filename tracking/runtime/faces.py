"""Face checks: catching a track that has settled on the wrong face of an object that depth cannot tell apart.

A cube turned 90 deg about an axis fills the same depth image, so ICP and the depth agreement are as content
with a track on the wrong face as with the right one; a track that drifts during a regrasp can snap onto such a
face and stay there, every check passing (the kinematic demo's seed 1 ended "reached" 90 deg off). Only the
texture tells. :func:`depth_ambiguous_rotations` finds, once per model, which of the 24 axis-permuting rotations
about the object's centre map its surface onto itself (all 23 others for a cube, none for a bunny);
:class:`FaceCheck` then compares, on one tracked frame in ``every``, the colours of the tracked pose with those of
one such alternative in turn (round robin), and says when the alternative explains the image clearly better.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from tracking.runtime.registration import octahedral_rotations


def depth_ambiguous_rotations(points: np.ndarray, centre: np.ndarray, tolerance_m: float) -> list[np.ndarray]:
    """The axis-permuting rotations S (3x3, object frame, about ``centre``), identity excluded, under which the
    surface samples (``points``, N x 3 m) land on average within ``tolerance_m`` of the nearest sample: the
    object's shape, hence its depth image, is the same turned by S. (With 2500 samples a cube's symmetries give
    1.2 mm, half the samples' spacing; the nearest other rotation of the truck and the LM duck 4.2-4.3 mm, of the
    bunny 15 mm.)"""
    pts = np.asarray(points, float)
    c = np.asarray(centre, float)
    tree = cKDTree(pts)
    out = []
    for S in octahedral_rotations():
        if np.allclose(S, np.eye(3)):
            continue
        moved = (pts - c) @ S.T + c
        if float(tree.query(moved)[0].mean()) <= tolerance_m:
            out.append(S)
    return out


class FaceCheck:
    """Which alternative to compare on which frame, and whether it wins.

    ``every``: frames between checks (a check renders the object twice); ``ratio``: the alternative wins when its
    colour error is below ``ratio`` x the tracked pose's; ``confirm``: it must win on this many checks in a row
    (the next checks compare the same alternative again), so that one frame's occlusion or glare does not turn
    a right track."""

    def __init__(self, alternatives: list[np.ndarray], every: int, ratio: float, confirm: int) -> None:
        if every < 1 or confirm < 1 or not 0.0 < ratio < 1.0:
            raise ValueError(f"FaceCheck needs every >= 1, confirm >= 1 and 0 < ratio < 1 (got {every}, {confirm}, "
                             f"{ratio})")
        self.alternatives, self.every, self.ratio, self.confirm = alternatives, every, ratio, confirm
        self.next_index = 0
        self.wins = 0
        self.frames = 0

    def reset(self) -> None:
        """Start over (after an initialization or a re-initialization)."""
        self.wins = 0
        self.frames = 0

    def due(self) -> np.ndarray | None:
        """Count a tracked frame; the alternative to compare on it, or None when no check is due."""
        if not self.alternatives:
            return None
        self.frames += 1
        if self.wins == 0 and self.frames % self.every != 0:
            return None
        return self.alternatives[self.next_index]

    def judge(self, tracked_error: float, alternative_error: float) -> bool:
        """Record one comparison of colour errors (lower is better); True when the alternative has now won
        ``confirm`` times in a row (the caller turns the track to it)."""
        if np.isfinite(alternative_error) and alternative_error < self.ratio * tracked_error:
            self.wins += 1
            if self.wins >= self.confirm:
                self.wins = 0
                return True
            return False
        self.wins = 0
        self.next_index = (self.next_index + 1) % len(self.alternatives)
        return False
