"""The per-frame 6D pose tracker: crop at the last pose, render there, network step, ICP, Kalman filter.

    tracker = Tracker("models/cube", intrinsics)
    tracker.init(frame, T_cam_obj)          # or tracker.init(frame) to find the object by registration
    estimate = tracker.update(next_frame)   # PoseEstimate(t, T_cam_obj, covariance, state, score, ...)

Each update predicts the pose at the frame's time (constant velocity), crops the observed RGB-D
around it, renders the object there (crop window only), lets the network (its traced inference form,
network.inference_net) estimate the remaining motion, refines with point-to-plane ICP (projective data
association, each camera-facing model sample paired with the frame's depth at its pixel, by default; open3d's
nearest-neighbour ICP of the crop's points without ``TrackerConfig.projective_icp``), and fuses the
result in a Kalman filter (on the pose of the object's centre) with a Mahalanobis gate whose initial
uncertainty follows where the first pose came from (``init(..., source=...)``). A textured symmetric
object has its rotation aligned to the frame's colours (tracking.runtime.photometric); when its network learnt
no rotation (its card), the network step is left out: one albedo rendering at the prediction serves
ICP and the colour alignment, and the network's translation runs only on frames whose depth agreement
drops. A pose the depth does not confirm, a measurement the filter's gate rejects that the depth confirms less
than the track's good frames, or a pose that the model's calibrated loss detector (tracking.runtime.confidence)
says is off, for a few of the last frames makes the track ``lost``; the
tracker then searches the workspace by global registration each frame until it finds the object
again (``recovered``), then goes on ``tracking``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from synth_data.renderer.raycast import Light, crop_window, render
from synth_data.sensor.intrinsics import Intrinsics
from synth_data.training.pairs import perturb_pose
from tracking.runtime.confidence import frame_features, load_detector
from tracking.runtime.faces import FaceCheck, depth_ambiguous_rotations
from tracking.runtime.frame import Frame, crop_frame
from tracking.runtime.icp import (
    backproject,
    facing_points,
    pose_agreement,
    refine,
    refine_projective,
)
from tracking.runtime.kalman import INIT_SOURCES, PoseKalman
from tracking.runtime.model_card import load_tracker_model, rotation_learnt
from tracking.runtime.motion import MotionWindow
from tracking.runtime.network import decode_output, encode_rgbd_tensor, inference_net
from tracking.runtime.photometric import Template, albedo_template, has_texture, refine_rotation
from tracking.runtime.registration import (
    Workspace,
    colour_error,
    disambiguate,
    register,
    turned_about_centre,
    visible_mask,
)
from tracking.runtime.tracker_config import PoseEstimate, TrackerConfig


class Tracker:
    """Tracks one object with a trained model (see module docstring)."""

    def __init__(self, model_dir: str | Path, intrinsics: Intrinsics | None = None,
                 cfg: TrackerConfig = TrackerConfig(), mesh: str | None = None,
                 workspace: Workspace | None = None, plausible: Callable[[np.ndarray], bool] | None = None):
        self.cfg = cfg
        # where the object can be (T_cam_obj -> bool; control.run: in the hand's reach): a tracked pose outside
        # it is a bad frame, a re-initialization outside it is not taken; None: anywhere
        self.plausible = plausible
        self.tm = load_tracker_model(model_dir, mesh, device=cfg.device)
        self.device = next(self.tm.net.parameters()).device
        self.model = self.tm.model
        self.intrinsics = intrinsics
        self.workspace = workspace
        self.points, self.normals = self.model.surface_samples(cfg.samples, seed=0)
        self.centre = self.model.bounding_sphere[0]
        _ = self.model.diameter  # computed (and cached) now rather than in the first frame
        self.light = Light()
        self.rng = np.random.default_rng(0)
        # depth cannot see a symmetric object's rotation; its texture can
        self.photometric = cfg.use_photometric and self.model.symmetric and has_texture(self.model)
        # a network that learnt no rotation of a symmetric textured object only adds noise to what ICP (its
        # position) and the colour alignment (its rotation) measure better
        self.use_network = cfg.use_network if cfg.use_network is not None else \
            not (self.photometric and not rotation_learnt(self.tm.card))
        self.kf: PoseKalman | None = None
        self.last: PoseEstimate | None = None
        self.last_good_T: np.ndarray | None = None
        self.last_good_t = -math.inf  # its time (s)
        self.good_frames = 0  # good frames since the last (re-)initialization
        # local re-takes in a row (TrackerConfig.reinit_local_retakes) and good frames since the last one
        self.local_retakes, self.good_since_retake = 0, 0
        self.motion = MotionWindow(cfg.motion_window)
        faces = [] if self.model.symmetric or cfg.face_check_every <= 0 or not has_texture(self.model) else \
            depth_ambiguous_rotations(self.points, self.centre, cfg.face_ambiguity_m)
        self.face_check = FaceCheck(faces, cfg.face_check_every, cfg.face_check_ratio, cfg.face_check_confirm) \
            if faces else None
        self.bad_frames = 0
        self.typical_score: float | None = None  # running mean of the depth agreement of good frames (no network)
        self.confirmed_score: float | None = None  # running mean of the depth agreement of the good frames
        self.loss_detector = load_detector(self.tm.folder, self.model.sha256) if cfg.use_loss_detector else None
        self.recent_bad: deque[bool] = deque(maxlen=max(1, cfg.lost_window))
        self.p_off: float | None = None
        self.icp_cfg = replace(cfg.icp, iterations=min(cfg.icp.iterations, cfg.icp.symmetric_iterations)) \
            if self.model.symmetric else cfg.icp
        torch.set_num_threads(cfg.threads)
        cv2.setNumThreads(cfg.threads)  # the photometric step's blurs ran on every core otherwise
        self.net = inference_net(self.tm.net, self.device)  # batch norm folded, traced: the same function, faster
        self._warm_up()

    @classmethod
    def from_model_dir(cls, model_dir: str | Path, **kwargs) -> Tracker:
        """A tracker for a model folder; intrinsics are taken from the first frame."""
        return cls(model_dir, **kwargs)

    # ------------------------------------------------------------------------------------------- api
    def init(self, frame: Frame, T_cam_obj: np.ndarray | None = None, source: str | None = None) -> PoseEstimate:
        """Start tracking at a known pose, or (``T_cam_obj`` None) find the object by global registration
        in the workspace (the tracker's ``workspace``, else the whole depth image up to 1.5 m).

        ``source`` says where the pose came from (kalman.INIT_SOURCES: ground_truth, pose_file, registration;
        default ground_truth for a given pose, registration without one) and sets the filter's initial
        uncertainty (KalmanConfig.init_std), so the first correction of an imprecise pose is taken. The
        estimate returned is the initial pose itself (flag ``init:<source>``), not a measurement."""
        self.intrinsics = self.intrinsics or frame.intrinsics
        frame = self._clean(frame)[0]
        state, score = "tracking", 1.0
        source = source or ("registration" if T_cam_obj is None else "ground_truth")
        if source not in INIT_SOURCES:
            raise ValueError(f"Tracker.init: source {source!r}: use one of {', '.join(INIT_SOURCES)}")
        if T_cam_obj is None:
            source = "registration"
            ws = self.workspace or Workspace(centre=(0.0, 0.0, 0.75), half_extents=(0.75, 0.75, 0.75))
            found = register(frame.depth, self.intrinsics, self.points, self.normals, ws, self.cfg.registration,
                             self.rng)
            T_cam_obj, score = found.T_cam_obj, found.agreement
            state = "tracking" if found.success else "lost"
            if found.success:
                T_cam_obj = self._by_appearance(frame, T_cam_obj)
        T_cam_obj = np.asarray(T_cam_obj, float)
        R = T_cam_obj[:3, :3] if T_cam_obj.shape == (4, 4) else None
        if R is None or not np.all(np.isfinite(T_cam_obj)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) \
                or np.linalg.det(R) <= 0:
            raise ValueError("Tracker.init: the first pose must be a finite 4x4 rigid transform (T_cam_obj, metres)")
        self.kf = PoseKalman(self._to_centre(T_cam_obj), self.cfg.kalman, source=source)
        self.init_source = source
        self._restart_checks(frame.t, T_cam_obj if state == "tracking" else None)
        self.bad_frames = 0 if state == "tracking" else self.cfg.lost_after
        self.recent_bad.clear()
        self.typical_score = None
        self.confirmed_score = None
        self.last = PoseEstimate(frame.t, T_cam_obj, self.kf.pose_covariance(), state, score, frame.index,
                                 (f"init:{source}",))
        return self.last

    def update(self, frame: Frame) -> PoseEstimate:
        """Track into a new frame; never raises for bad frames (they are flagged in the estimate)."""
        if self.last is None or self.kf is None:
            raise RuntimeError("Tracker.update called before init")
        t_start = time.perf_counter()
        frame, flags = self._clean(frame)
        if frame.index == self.last.frame_index:
            return self._repeat(self.last, flags + ("repeated",))
        if frame.index > self.last.frame_index + 1:
            flags += (f"dropped:{frame.index - self.last.frame_index - 1}",)
        dt = frame.t - self.last.t
        if dt <= 0:  # the frame keeps a time just after the last good one, so the next dt stays sane
            flags += ("time_backwards",)
            dt = self.cfg.nominal_dt_s
            frame = Frame(frame.index, self.last.t + dt, frame.rgb, frame.depth, frame.intrinsics)
        timings: dict[str, float] = {}
        T_prior = self._from_centre(self.kf.predict(dt)) if self.cfg.use_kalman else self.last.T_cam_obj
        if "no_depth" in flags and self.last.state != "lost":  # nothing to measure: coast on the prediction
            self.bad_frames += 1
            state = "lost" if self.bad_frames >= self.cfg.lost_after else self.last.state
            self.last = PoseEstimate(frame.t, T_prior, self.kf.pose_covariance(), state, 0.0, frame.index, flags,
                                     {"total": time.perf_counter() - t_start})
            return self.last
        if self.last.state == "lost":
            return self._lost_or_recover(frame, T_prior, flags, timings, t_start)
        T_meas, score = self._measure(frame, T_prior, timings)
        t0 = time.perf_counter()
        gated = False
        if self.cfg.use_kalman:
            if not self.kf.update(self._to_centre(T_meas)):
                flags += ("gated",)
            elif self.kf.gated:
                flags += ("reseeded",)
            gated = self.kf.gated
            if self.model.symmetric:  # only the network and colour see this rotation, not depth: a velocity
                self.kf.set_rotation(T_meas[:3, :3])  # model on it would integrate their bias and run off
            T_out = self._from_centre(self.kf.T)
        else:
            T_out = T_meas
            self.kf.reset(self._to_centre(T_meas))
        timings["filter"] = time.perf_counter() - t0
        off = self._off(frame, T_meas, timings)
        if off:
            flags += ("off",)
        if self.plausible is not None and not self.plausible(T_out):
            flags += ("implausible",)
            off = True  # a bad frame, as a pose the loss detector flags
        # a measurement the filter's gate rejects leaves the output coasting on the prediction, or (after
        # KalmanConfig.reset_after_rejections of them) jumping to it: a bad frame unless the depth confirms it as
        # well as it confirms the track's good frames
        unconfirmed = gated and (self.confirmed_score is None
                                 or score < self.cfg.gated_confirm_frac * self.confirmed_score)
        if not (score < self.cfg.min_score or off):
            T_turned = self._face_turn(frame, T_out, timings)
            if T_turned is not None:  # the same depth, the colours of another face: the filter starts there afresh
                flags += ("face_turned",)
                T_out = T_turned
                self.kf.reset(self._to_centre(T_out), source="registration")
                self.motion.clear()
                self.last_good_T, self.last_good_t = T_out, frame.t
        too_fast = self.motion.push(frame.t, T_out) > self.cfg.max_turn_rate
        if too_fast:  # the window's frames may be the runaway's: its oldest pose is the last one to trust
            flags += ("too_fast",)
            t_old, T_old = self.motion.oldest()
            if self.last_good_t > t_old:
                self.last_good_T, self.last_good_t = T_old, t_old
        self.recent_bad.append(score < self.cfg.min_score or off or unconfirmed or too_fast)
        if self.recent_bad[-1]:
            self.bad_frames += 1
        else:
            self.bad_frames = 0
            self.good_frames += 1
            self.good_since_retake += 1
            if self.good_since_retake >= self.cfg.reinit_prior_frames:  # the track has held again since
                self.local_retakes = 0
            self.last_good_T, self.last_good_t = T_out, frame.t
            if not gated:
                self.confirmed_score = score if self.confirmed_score is None else \
                    0.9 * self.confirmed_score + 0.1 * score
        lost = self.bad_frames >= self.cfg.lost_after or sum(self.recent_bad) >= self.cfg.lost_after
        state = "lost" if lost else "tracking"
        timings["total"] = time.perf_counter() - t_start
        self.last = PoseEstimate(frame.t, T_out, self.kf.pose_covariance(), state, score, frame.index, flags,
                                 timings, self.p_off)
        return self.last

    # ------------------------------------------------------------------------------------- internals
    def _warm_up(self) -> None:
        """Render the object and run the network once, so that loading the renderer's compiled kernels,
        building its ray-casting structure and the network's first pass happen here and not in the
        first tracked frame."""
        T = np.eye(4)
        T[:3, 3] = [0.0, 0.0, 0.5] - self.centre
        cam = Intrinsics(200.0, 200.0, 15.5, 15.5, 32, 32)
        render(self.model, T, cam, light=self.light, nthreads=1)
        x = torch.zeros((1, 4, self.tm.cfg.crop_px, self.tm.cfg.crop_px), device=self.device)
        x = x.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            for _ in range(3):  # TorchScript optimizes the graph on its first calls
                self.net(x, x)
        depth = np.full((32, 32), 0.5, np.float32)  # ICP's and the score's compiled kernels: loaded (or compiled)
        pts, nrm = facing_points(self.points, self.normals, T)
        refine_projective(depth, cam, pts, nrm, T, self.icp_cfg)
        pose_agreement(self.points, self.normals, T, depth, cam)

    def _to_centre(self, T_cam_obj: np.ndarray) -> np.ndarray:
        """The pose moved to the object's centre (the Kalman filter's state: a rotation about the centre,
        as in-hand motion mostly is, then leaves its position alone, wherever the model's origin lies)."""
        T = np.array(T_cam_obj, float)
        T[:3, 3] = T[:3, :3] @ self.centre + T[:3, 3]
        return T

    def _from_centre(self, T_cam_centre: np.ndarray) -> np.ndarray:
        """Inverse of ``_to_centre``: the model origin's pose."""
        T = np.array(T_cam_centre, float)
        T[:3, 3] = T[:3, 3] - T[:3, :3] @ self.centre
        return T

    def _clean(self, frame: Frame) -> tuple[Frame, tuple[str, ...]]:
        """The frame with NaN/negative depth zeroed, and flags saying what was wrong."""
        flags: tuple[str, ...] = ()
        depth = frame.depth
        lo, hi = (float(depth.min()), float(depth.max())) if depth.size else (0.0, 0.0)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo >= 0):  # min and max are NaN if any value is
            bad = ~np.isfinite(depth) | (depth < 0)
            depth = np.where(bad, 0.0, depth).astype(np.float32)
            flags += ("nan_depth",)
            hi = float(depth.max()) if depth.size else 0.0
        if not hi > 0:
            flags += ("no_depth",)
        if depth is not frame.depth:
            frame = Frame(frame.index, frame.t, frame.rgb, depth, frame.intrinsics)
        return frame, flags

    def _repeat(self, est: PoseEstimate, flags: tuple[str, ...]) -> PoseEstimate:
        """The previous estimate again, flagged (a repeated frame carries no new information)."""
        return PoseEstimate(est.t, est.T_cam_obj, est.covariance, est.state, est.score, est.frame_index, flags, {})

    def _net_step(self, frame: Frame, T: np.ndarray, timings: dict[str, float],
                  rotation: bool = True) -> tuple[np.ndarray, dict]:
        """One network correction of pose T on a frame (its translation alone unless ``rotation``); returns
        the new pose and the crop data."""
        cfg = self.tm.cfg
        window = crop_window(T, self.centre, self.model.diameter, self.intrinsics)
        crop_cam = self.intrinsics.crop(*window, cfg.crop_px)
        t0 = time.perf_counter()
        ren = render(self.model, T, crop_cam, light=self.light, nthreads=1)
        obs_rgb, obs_depth = crop_frame(frame, window, cfg.crop_px, self.tm.crop_scheme)
        t1 = time.perf_counter()
        z_centre = (T[:3, :3] @ self.centre + T[:3, 3])[2]
        x_ren = encode_rgbd_tensor(ren.rgb, ren.depth, z_centre, self.model.diameter, self.device)
        x_obs = encode_rgbd_tensor(obs_rgb, obs_depth, z_centre, self.model.diameter, self.device)
        with torch.inference_mode():
            t_norm, r_norm = self.net(x_ren, x_obs)
        d_t, d_rot = decode_output(t_norm.cpu().numpy()[0], r_norm.cpu().numpy()[0], cfg)
        t2 = time.perf_counter()
        timings["render"] = timings.get("render", 0.0) + (t1 - t0)
        timings["network"] = timings.get("network", 0.0) + (t2 - t1)
        crop = {"cam": crop_cam, "depth": obs_depth, "ren_depth": ren.depth, "ren_mask": ren.mask > 0,
                "z_centre": z_centre}
        return perturb_pose(T, d_t, d_rot if rotation else np.zeros(3)), crop

    def _icp(self, frame: Frame, T: np.ndarray, crop: dict, timings: dict[str, float]) -> np.ndarray:
        """ICP onto the frame's depth of the model at T: by projective association (TrackerConfig.projective_icp),
        else of the crop's depth points near the rendered surface (open3d)."""
        t0 = time.perf_counter()
        model_pts, model_nrm = facing_points(self.points, self.normals, T)
        if self.cfg.projective_icp:
            result = refine_projective(frame.depth, self.intrinsics, model_pts, model_nrm, T, self.icp_cfg, self.rng)
        else:
            ren_depth, obs = crop["ren_depth"], crop["depth"]
            inner = cv2.erode(crop["ren_mask"].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            near_render = inner & (np.abs(obs - ren_depth) < self.cfg.icp.depth_gate_m)  # not fingers, not palm
            points = backproject(obs, crop["cam"], near_render)
            result = refine(points, model_pts, model_nrm, T, self.icp_cfg, self.rng)
        T_new = result.T_cam_obj if result.converged else T
        if result.converged and self.model.symmetric:  # geometry cannot fix a symmetric object's rotation
            c = T_new[:3, :3] @ self.centre + T_new[:3, 3]
            T_new = T.copy()
            T_new[:3, 3] = c - T[:3, :3] @ self.centre
        timings["icp"] = timings.get("icp", 0.0) + time.perf_counter() - t0
        return T_new

    def _restart_checks(self, t: float, T: np.ndarray | None, keep_anchor: bool = False) -> None:
        """Forget what the turn-rate and face checks and the re-initialization prior learnt of the track before a
        (re-)initialization at pose T at time t (s); T None: nothing was found, no pose to trust. ``keep_anchor``
        (a track taken up from its last trusted pose): the re-initialization prior (that pose, its time, the good
        frames behind it) is kept."""
        if not keep_anchor:
            self.last_good_T = None if T is None else np.array(T, float)
            self.last_good_t = t if T is not None else -math.inf
            self.good_frames = 0
            self.local_retakes = 0
        self.motion.clear()
        if T is not None:
            self.motion.push(t, np.array(T, float))
        if self.face_check is not None:
            self.face_check.reset()

    def _appearance(self, frame: Frame, T: np.ndarray) -> Callable[[np.ndarray], float]:
        """The colour error (registration.colour_error, lower is better) of a candidate pose against the frame, in
        the crop around pose T, on the pixels where the depth shows the object (not a finger in front of it)."""
        cfg = self.tm.cfg
        window = crop_window(T, self.centre, self.model.diameter, self.intrinsics)
        crop_cam = self.intrinsics.crop(*window, cfg.crop_px)
        obs_rgb, obs_depth = crop_frame(frame, window, cfg.crop_px, self.tm.crop_scheme)

        def appearance(T_candidate: np.ndarray) -> float:
            ren = render(self.model, T_candidate, crop_cam, light=self.light, nthreads=1)
            return colour_error(obs_rgb, ren.rgb, visible_mask(ren.mask > 0, ren.depth, obs_depth))

        return appearance

    def _by_appearance(self, frame: Frame, T: np.ndarray, prior_R: np.ndarray | None = None) -> np.ndarray:
        """Of T and its axis-permuted variants that the depth confirms, the one within 45 deg of ``prior_R``
        (a recent good frame's rotation) where there is one, else the one whose rendering matches the frame's
        colours best where the object is seen (depth alone cannot tell a cube's faces apart; pixels a finger
        hides are left out, registration.visible_mask)."""
        return disambiguate(T, lambda T_c: self._score(frame, T_c), self._appearance(frame, T), self.centre,
                            prior_R=prior_R)

    def _face_turn(self, frame: Frame, T_out: np.ndarray, timings: dict[str, float]) -> np.ndarray | None:
        """The track turned onto another face where the face check says the track is on the wrong one (its
        alternative's colours explain the frame clearly better, ``confirm`` checks in a row), else None."""
        S = self.face_check.due() if self.face_check is not None else None
        if S is None:
            return None
        t0 = time.perf_counter()
        T_alt = turned_about_centre(T_out, S, self.centre)
        appearance = self._appearance(frame, T_out)
        turn = self.face_check.judge(appearance(T_out), appearance(T_alt))
        timings["face_check"] = time.perf_counter() - t0
        return T_alt if turn else None

    def _score(self, frame: Frame, T: np.ndarray) -> float:
        """Depth agreement of the model's camera-facing samples at T with the frame's depth."""
        return pose_agreement(self.points, self.normals, T, frame.depth, self.intrinsics, self.cfg.score_tolerance_m)

    def _off(self, frame: Frame, T: np.ndarray, timings: dict[str, float]) -> bool:
        """Whether the model's loss detector (tracking.runtime.confidence) says pose T is off by more than its
        calibrated bound (its probability kept in ``p_off``); False without a detector."""
        if self.loss_detector is None:
            return False
        t0 = time.perf_counter()
        self.p_off = float(self.loss_detector.p_off(frame_features(self.loss_detector, self.model, self.points,
                                                                   self.normals, T, frame, self.intrinsics,
                                                                   self.light)))
        timings["confidence"] = time.perf_counter() - t0
        return self.p_off >= self.loss_detector.threshold

    def _measure(self, frame: Frame, T_prior: np.ndarray, timings: dict[str, float]) -> tuple[np.ndarray, float]:
        """Network (+ICP) steps from the prior; more steps while the depth does not confirm the result."""
        if not self.use_network:
            return self._measure_without_network(frame, T_prior, timings)
        T = T_prior
        score = -1.0
        for _ in range(1 + self.cfg.extra_iterations):
            T_step, crop = self._net_step(frame, T, timings)
            t0 = time.perf_counter()
            step_score = self._score(frame, T_step)
            timings["score"] = timings.get("score", 0.0) + time.perf_counter() - t0
            if self.cfg.use_icp:
                T_step, step_score = self._icp_step(frame, T_step, step_score, crop, timings)
            if step_score > score:
                T, score = T_step, step_score
            if score >= self.cfg.retry_below_score:
                break
        if self.photometric and score >= self.cfg.min_score:
            T = self._photometric_step(frame, T, None, timings)
        return T, score

    def _icp_step(self, frame: Frame, T: np.ndarray, score: float, crop: dict,
                  timings: dict[str, float]) -> tuple[np.ndarray, float]:
        """ICP from T (with its depth agreement ``score``); ICP's pose and score are kept unless the depth
        agrees with it ``icp_score_margin`` less than with T."""
        T_icp = self._icp(frame, T, crop, timings)
        icp_score = self._score(frame, T_icp)
        return (T_icp, icp_score) if icp_score >= score - self.cfg.icp_score_margin else (T, score)

    def _photometric_step(self, frame: Frame, T: np.ndarray, template: Template | None,
                          timings: dict[str, float]) -> np.ndarray:
        """T with its rotation aligned to the frame's colours (tracking.runtime.photometric), timed."""
        t0 = time.perf_counter()
        T = refine_rotation(self.model, T, frame, self.intrinsics, self.centre, self.cfg.photometric,
                            template).T_cam_obj
        timings["photometric"] = time.perf_counter() - t0
        return T

    def _measure_without_network(self, frame: Frame, T_prior: np.ndarray,
                                 timings: dict[str, float]) -> tuple[np.ndarray, float]:
        """ICP (+ colour alignment) from the prior, with one rendering: the albedo at the prior, whose depth
        gates ICP's points and whose colours are the alignment's template."""
        t0 = time.perf_counter()
        tpl = albedo_template(self.model, T_prior, frame, self.intrinsics, self.centre, self.cfg.photometric)
        t1 = time.perf_counter()
        score = self._score(frame, T_prior)
        timings["render"] = t1 - t0
        timings["score"] = time.perf_counter() - t1
        T = T_prior
        if self.cfg.use_icp:
            crop = {"cam": tpl.cam, "depth": tpl.obs_depth, "ren_depth": tpl.render.depth,
                    "ren_mask": tpl.render.mask > 0}
            T, score = self._icp_step(frame, T_prior, score, crop, timings)
        if self.typical_score is not None and score < self.cfg.rescue_below * self.typical_score:
            T_net, crop = self._net_step(frame, T, timings, rotation=False)
            if self.cfg.use_icp:
                T_net = self._icp(frame, T_net, crop, timings)
            net_score = self._score(frame, T_net)
            if net_score > score:
                T, score = T_net, net_score
        if score >= self.cfg.min_score:
            self.typical_score = score if self.typical_score is None else 0.9 * self.typical_score + 0.1 * score
        if self.photometric and score >= self.cfg.min_score:
            T = self._photometric_step(frame, T, tpl, timings)
        return T, score

    def _lost_or_recover(self, frame: Frame, T_prior: np.ndarray, flags: tuple[str, ...],
                         timings: dict[str, float], t_start: float) -> PoseEstimate:
        """While lost (or with no depth), search the workspace; report recovered when found."""
        state, T_out, score = "lost", self.last.T_cam_obj, 0.0
        self.p_off = None
        if "no_depth" not in flags:
            recent = self.last_good_T is not None and frame.t - self.last_good_t <= self.cfg.reinit_prior_s \
                and self.good_frames >= self.cfg.reinit_prior_frames \
                and self.local_retakes < self.cfg.reinit_local_retakes
            prior = self.last_good_T[:3, :3] if recent else None
            ws = self.workspace
            if recent:
                half = 0.5 * self.model.diameter + self.cfg.reinit_margin_m
                ws = Workspace(tuple(self._to_centre(self.last_good_T)[:3, 3]), (half,) * 3)
            elif ws is None:
                centre = (self.last_good_T if self.last_good_T is not None else T_prior)[:3, 3]
                ws = Workspace(tuple(centre), (self.cfg.workspace_half_m,) * 3)
            T_found, found_score, how = None, 0.0, "registration"
            if recent and self.confirmed_score is not None:  # the object held where it was: track on from there
                T_local, s_local = self._measure(frame, self.last_good_T, timings)
                if s_local >= self.cfg.gated_confirm_frac * self.confirmed_score:
                    T_found, found_score, how = T_local, s_local, "local"
            if T_found is None:
                t0 = time.perf_counter()
                found = register(frame.depth, self.intrinsics, self.points, self.normals, ws,
                                 self.cfg.registration, self.rng)
                timings["registration"] = time.perf_counter() - t0
                if found.success:
                    T_found, found_score = self._by_appearance(frame, found.T_cam_obj, prior), found.agreement
            if T_found is not None and self.plausible is not None and not self.plausible(T_found):
                flags += ("reinit_implausible",)
                T_found = None
            if T_found is not None and not self._off(frame, T_found, timings):
                state, T_out, score = "recovered", T_found, found_score
                flags += (f"reinit:{how}",)
                self.kf.reset(self._to_centre(T_out), source="registration")
                self.bad_frames = 0
                self.recent_bad.clear()
                self.typical_score = None
                # taken up locally, it is the same track: its last trusted pose, good frames and confirmed
                # score stay, so a loss again soon after searches around that pose again, not the workspace
                if how == "local":
                    self.local_retakes += 1
                    self.good_since_retake = 0
                else:
                    self.confirmed_score = None
                self._restart_checks(frame.t, T_out, keep_anchor=how == "local")
        timings["total"] = time.perf_counter() - t_start
        cov = self.kf.pose_covariance() if state == "recovered" else np.eye(6) * 1e6
        self.last = PoseEstimate(frame.t, T_out, cov, state, score, frame.index, flags, timings, self.p_off)
        return self.last
