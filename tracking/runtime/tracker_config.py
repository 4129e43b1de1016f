"""What the tracker is told and what it says: ``TrackerConfig`` (which stages run, their thresholds, in metres,
seconds and radians) and ``PoseEstimate`` (one frame's output; its state one of tracking.offline.poselog.STATES).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tracking.runtime.icp import ICPConfig
from tracking.runtime.kalman import KalmanConfig
from tracking.runtime.photometric import PhotometricConfig
from tracking.runtime.registration import RegistrationConfig


@dataclass(frozen=True)
class TrackerConfig:
    """Which stages run and their thresholds (metres, seconds)."""

    use_network: bool | None = None  # None: unless the network learnt no rotation and colour alignment does it
    use_icp: bool = True
    use_kalman: bool = True
    use_photometric: bool = True  # colour alignment of the rotation, for textured symmetric objects only
    extra_iterations: int = 1  # further network (+ICP) steps on a frame whose result the depth does not confirm
    retry_below_score: float = 0.2  # ... that is, whose depth agreement is below this
    rescue_below: float = 0.8  # without the network: its step is taken only where the depth agreement falls
    # below this fraction of its running mean (a push too fast for ICP); its rotation is left out
    samples: int = 2500  # model surface samples for ICP and scoring
    score_tolerance_m: float = 0.01
    icp_score_margin: float = 0.02  # ICP's pose is kept unless the depth agrees with it this much less
    min_score: float = 0.2  # depth agreement below this is a bad frame
    lost_after: int = 3  # bad frames in a row before the track is declared lost
    lost_window: int = 5  # ... or this many bad frames among the last lost_window
    gated_confirm_frac: float = 0.8  # a measurement the filter's gate rejects is a bad frame unless its depth
    # agreement reaches this fraction of the running mean of the track's good frames (the object really moved:
    # a regrasp's jump, confirmed by the depth); with no good frame yet it is a bad frame
    max_turn_rate: float = 2.5  # rad/s: a frame whose track turned faster than this over the last motion_window
    # frames is bad (tracking.runtime.motion: in 18 dry runs that reached the goal the tracks turned at most
    # 1.8 rad/s over 10 frames, the cube itself 0.86; runaways 2-30)
    motion_window: int = 10  # frames
    reinit_prior_s: float = 5.0  # a re-initialization within this long (s) of the last good frame of a track that
    # had at least reinit_prior_frames good frames since it started (not one that began on the wrong thing) takes,
    # of the symmetric alternatives the depth confirms, the one within 45 deg of that frame's rotation where one
    # is (an object held in a hand has not turned over; colour decides otherwise), and searches only a box of half
    # side half the object's diameter + reinit_margin_m around that frame's centre (not the fingers beside it)
    reinit_margin_m: float = 0.02
    reinit_prior_frames: int = 30
    # (such a re-initialization first tracks one step from that frame's pose, and takes the result where the
    # depth confirms it as gated_confirm_frac of the track's good frames: flag reinit:local; else registration;
    # a track taken up locally is the same track: it keeps that pose, its time and its good frames)
    reinit_local_retakes: int = 2  # ... at most this many times in a row: a track lost again before
    # reinit_prior_frames good frames after as many local re-takes is searched for by registration (a local
    # re-take that keeps returning a pose the loss detector rejects, 21 deg off in one CI run, is not repeated)
    face_check_every: int = 4  # for an object whose faces depth cannot tell apart (a cube; tracking.runtime.faces),
    # one tracked frame in this many compares the colours of the track with those of one such face in turn
    # (0: no face check); ...
    face_check_ratio: float = 0.8  # ... the other face wins with a colour error below this x the track's (on the
    # cube's benchmark sequence every wrong face scores >= 1.28x the true one, the truth <= 0.78x a wrong one), ...
    face_check_confirm: int = 2  # ... on this many checks in a row: the track is turned onto it
    face_ambiguity_m: float = 0.002  # a rotation that moves the surface samples on average less than this from
    # the nearest sample leaves the depth image as it is
    use_loss_detector: bool = True  # a frame whose pose the model's calibrated loss detector (loss_detector.json,
    # tracking.runtime.confidence) says is off counts as bad, and a re-initialization it rejects is not taken
    workspace_half_m: float = 0.15  # re-initialization searches this box around the last good pose
    nominal_dt_s: float = 1 / 60
    threads: int = 1  # torch's and OpenCV's threads (both process-wide): one, so the tracker keeps to one core
    device: str = "cpu"  # where the network runs: cpu, cuda, or auto (CUDA when torch sees one)
    projective_icp: bool = True  # True: ICP by projective data association on the frame's depth
    # (icp.refine_projective, 5-8x faster than open3d's and as accurate on the benchmark);
    # False: open3d's nearest-neighbour ICP of the crop's depth points near the rendering (icp.refine)
    icp: ICPConfig = field(default_factory=ICPConfig)
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)


@dataclass
class PoseEstimate:
    """One tracker output: time (s), pose (4x4 metres), 6x6 covariance (m^2, rad^2) of (the position of the
    object's centre, rotation), state, score (depth agreement in [0, 1]), the frame index, flags about the
    input, and stage timings (s)."""

    t: float
    T_cam_obj: np.ndarray
    covariance: np.ndarray
    state: str
    score: float
    frame_index: int
    flags: tuple[str, ...] = ()
    timings: dict[str, float] = field(default_factory=dict)
    p_off: float | None = None  # the loss detector's probability that the measured pose is off (None without one)
