"""Loop closure over VIO keyframes: place recognition (ORB bag of words, inverted file), geometric verification
(the candidate keyframe's VIO landmarks, projected with the query's VIO pose, matched to the query's corners by
gravity-steered ORB descriptors; PnP + RANSAC; its covariance, gravity and drift checks),
temporal consistency (two verified matches in a row that agree) and a 4-DoF pose graph that yields ``T_map_odom``.

A false loop is worse than none, so a match must pass every check:
- the candidate is older than ``min_age_s`` and scores at least ``min_score`` and ``min_score_ratio`` x the query's
  score against its previous keyframe (how alike consecutive views are here);
- PnP finds ``min_inliers`` inliers (and ``min_inlier_ratio`` of the matches) at ``pnp_threshold_px``, and its
  pose is certain within ``max_match_sigma_m`` (Gauss–Newton covariance);
- the matched attitude's gravity direction agrees with the VIO's within ``max_tilt_deg`` (roll and pitch are
  observable, so a match that tilts the camera is wrong);
- the correction it implies is within the drift the odometry can have accumulated since the candidate
  (``drift_abs_m`` + ``drift_rel`` x the path length, ``drift_yaw_deg`` + ``drift_yaw_deg_per_m`` x the path length):
  a look-alike place (a repeated façade) elsewhere implies an impossible jump;
- a second verified match within ``consistency_keyframes`` query keyframes lands near the same candidate (within
  ``consistency_window_s``) with a correction within ``consistency_m`` / ``consistency_deg`` of the first.

Segments and frames (relocalisation): each keyframe carries the VIO's segment. A lost segment re-initialises the VIO
anchored at the last good pose, but where the camera went meanwhile is unknown, so a new segment starts a new
*frame*: it stays joined to the previous keyframe by an :data:`~genie4d_core.slam.loop.pose_graph.UNRELATED` edge
(the pose stays continuous) and is matched against the older frames without guidance (descriptors over the whole
image, ``unguided_min_inliers``, no drift bound; gravity and consistency still apply). The first accepted loop into an
older frame moves the whole newer frame onto it (re-joins the map: one frame again). A loaded map
(:meth:`LoopCloser.load_map`) is frame 0, held fixed; the run localises into it the same way.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from genie4d_core.config.loop_closure import LoopClosureConfig
from genie4d_core.errors import ConfigError
from genie4d_core.slam.estimator import WindowEstimate
from genie4d_core.slam.frontend import undistort_points
from genie4d_core.slam.loop.database import PlaceDatabase
from genie4d_core.slam.loop.pose_graph import (
    UNRELATED,
    EdgeNoise,
    PoseGraph4Dof,
    relative_4dof,
    shift_4dof,
    wrap,
    yaw_of,
)
from genie4d_core.slam.loop.vocabulary import Vocabulary, bow_score
from genie4d_core.types import CameraModel

log = logging.getLogger("genie4d.slam.loop")

DEFAULT_VOCABULARY = Path(__file__).with_name("orb_vocabulary_1024.npz")
"""The vocabulary that ships (trained by ``genie4d train place-vocabulary`` on synthetic training worlds)."""


@dataclass(frozen=True)
class LoopEvent:
    """One accepted loop: query keyframe ``query`` matched keyframe ``match``; ``T_match_query`` is the query's body
    pose in the match's body frame as the match measured it; ``correction_m``/``correction_deg`` what it changed at
    the query (before optimisation)."""

    t_ns: int
    query: int
    match: int
    match_t_ns: int
    T_match_query: np.ndarray
    inliers: int
    score: float
    correction_m: float
    correction_deg: float
    sigma_m: float = 0.0
    """Standard deviation of the matched position (PnP's, from its reprojection Jacobian) [m]."""
    sigma_yaw_rad: float = 0.0
    """... of the matched yaw [rad]."""


@dataclass
class _Keyframe:
    key: int
    t_ns: int
    T_odom_body: np.ndarray
    path_m: float  # path length from the first keyframe
    lm_desc: np.ndarray  # (M, 32) descriptors at the landmarks' pixels
    lm_world: np.ndarray  # (M, 3) landmarks in the odom frame (the VIO's; refined while in its window)
    segment: int = 0  # the VIO segment (offset past a loaded map's)
    bow: tuple[np.ndarray, np.ndarray] | None = None
    lm_ids: np.ndarray | None = None  # (M,) the landmarks' VIO track ids (None: not refined)
    T_refined: np.ndarray | None = None  # the smoother's later estimate of T_odom_body (None: as first given)

    @property
    def T_measured(self) -> np.ndarray:
        """The pose the landmarks are consistent with: the smoother's refined one where known."""
        return self.T_odom_body if self.T_refined is None else self.T_refined


@dataclass
class _Verified:
    query_index: int
    event: LoopEvent
    correction: np.ndarray  # (4,) dx dy dz dyaw of the query's pose implied by the match
    frames: tuple[int, int] = (0, 0)  # (query's frame, match's frame) when verified
    T_map_matched: np.ndarray | None = None  # across frames: the query's body where the match puts it (map frame)
    T_map_query: np.ndarray | None = None  # ... and where the map had it then


@dataclass(frozen=True)
class Join:
    """A newer frame moved onto an older one by an accepted loop (a relocalisation, or a localisation in a loaded
    map): at the query keyframe's time ``t_ns``, segment ``segment`` (and the frame it was in) joined ``into_frame``,
    shifted by ``shift_m`` / ``shift_deg``."""

    t_ns: int
    segment: int
    into_frame: int
    shift_m: float
    shift_deg: float


@dataclass
class LoopStats:
    keyframes: int = 0
    queries: int = 0
    candidates: int = 0
    verified: int = 0
    accepted: int = 0
    rejected: dict = field(default_factory=dict)
    seconds_total: float = 0.0

    def reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1


class LoopCloser:
    """Feed every VIO keyframe (in time order); read :attr:`events`, :meth:`map_from_odom` and
    :meth:`corrected_keyframes`."""

    def __init__(self, camera: CameraModel, config: LoopClosureConfig | None = None,
                 vocabulary: Vocabulary | None = None) -> None:
        self.camera = camera
        self.config = config or LoopClosureConfig()
        self.vocabulary = vocabulary or Vocabulary.load(self.config.vocabulary or DEFAULT_VOCABULARY)
        self.T_body_cam = np.asarray(camera.T_body_cam, float)
        self.T_cam_body = np.linalg.inv(self.T_body_cam)
        self.focal_px = 0.5 * (camera.fx + camera.fy)
        self.orb = cv2.ORB_create(nfeatures=self.config.orb_features, fastThreshold=10)
        self.db = PlaceDatabase(self.vocabulary.size)
        self.graph = PoseGraph4Dof()
        self.keyframes: list[_Keyframe] = []
        self.events: list[LoopEvent] = []
        self.stats = LoopStats()
        self._recent: list[_Verified] = []
        self._prev_bow: tuple[np.ndarray, np.ndarray] | None = None
        self._frame: dict[int, int] = {}  # segment -> frame (segments related by the VIO or by a loop)
        self._segment_offset = 0  # a run's VIO segment s is segment s + offset (past a loaded map's)
        self._segment_start_key = 0
        self._run_start = 0  # keyframes before this index came from a loaded map
        self.loaded_map: Path | None = None
        self.joins: list[Join] = []
        self.causal: list[tuple[int, np.ndarray]] = []
        """(t_ns, T_map_odom) after each keyframe of this run: what a live consumer had at that time."""

    # --- saved maps ----------------------------------------------------------------------------------------------
    def load_map(self, folder: str | Path) -> int:
        """Localise against a saved place map (:meth:`save_map`): its keyframes become frame 0, fixed; this run's
        keyframes start a new frame and join it at their first accepted loop (:attr:`localised`). Only before the
        first keyframe. Returns the keyframes loaded; ConfigError for a folder that is not a place map or was made
        with another vocabulary."""
        from genie4d_core.slam.loop.place_map import read_place_map, vocabulary_digest

        if self.keyframes:
            raise ValueError("load_map: only before the first keyframe")
        saved = read_place_map(folder)
        if saved.vocabulary_sha256 != vocabulary_digest(self.vocabulary):
            raise ConfigError(f"place map {folder}: built with another place vocabulary than this loop closer's "
                              f"(loop_closure.vocabulary); use the vocabulary it was saved with")
        for s in saved.keyframes:
            key = len(self.keyframes)
            self.keyframes.append(_Keyframe(key, s.t_ns, s.T_map_body, s.path_m, s.lm_desc, s.lm_map, s.segment,
                                            s.bow))
            self.graph.add_fixed_node(key, s.T_map_body)
            self.db.add(key, s.bow)
            self._frame[s.segment] = 0
        self._run_start = self._segment_start_key = len(self.keyframes)
        self._segment_offset = max((s.segment for s in saved.keyframes), default=-1) + 1
        self.loaded_map = Path(folder)
        log.info("place map %s: %d keyframes loaded", folder, len(saved.keyframes))
        return len(saved.keyframes)

    def save_map(self, folder: str | Path, meta: dict | None = None) -> int:
        """Write the keyframes in the map's frame (a loaded map's and this run's that joined it; a segment that
        never re-joined is left out) with their optimised poses and landmarks moved into the map frame, to
        ``folder``; ``meta`` joins places.json. Returns the keyframes written."""
        from genie4d_core.slam.loop.place_map import SavedKeyframe, write_place_map

        frame0 = self._frame[self.keyframes[0].segment] if self.keyframes else 0
        out = []
        for kf in self.keyframes:
            if self._frame[kf.segment] != frame0:
                continue
            M = self.graph.corrected[kf.key] @ np.linalg.inv(kf.T_measured)  # the landmarks' own pose's correction
            out.append(SavedKeyframe(kf.t_ns, kf.segment, kf.path_m, self.graph.corrected[kf.key], kf.bow,
                                     kf.lm_desc, kf.lm_world @ M[:3, :3].T + M[:3, 3]))
        write_place_map(folder, out, self.vocabulary,
                        {"camera": {"fx": float(self.camera.fx), "fy": float(self.camera.fy),
                                    "cx": float(self.camera.cx), "cy": float(self.camera.cy),
                                    "width": int(self.camera.width), "height": int(self.camera.height)},
                         "loops": len(self.events), **(meta or {})})
        return len(out)

    # --- input ---------------------------------------------------------------------------------------------------
    def add_keyframe(self, t_ns: int, image: np.ndarray, T_odom_body: np.ndarray, lm_px: np.ndarray,
                     lm_world: np.ndarray, track_px: np.ndarray | None = None, segment: int = 0,
                     lm_ids: np.ndarray | None = None, window: WindowEstimate | None = None) -> LoopEvent | None:
        """One keyframe: its image (gray or colour, distorted), the VIO pose, and its landmarks: (M, 2) distorted
        pixels in this image and (M, 3) positions in the odom frame; ``track_px`` (K, 2): the front-end's tracked
        corners in this image (query corners beside the dense ones); ``segment``: the VIO's segment (a change means
        the VIO lost track in between); ``lm_ids`` (M,): the landmarks' track ids and ``window``: the smoother's
        window after this keyframe, with which the keyframes still in it are refined (``refine_from_window``).
        Returns the loop accepted here, if any."""
        t0 = time.perf_counter()
        cfg = self.config
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        T = np.asarray(T_odom_body, float)
        key = len(self.keyframes)
        _, desc = self.orb.detectAndCompute(gray, None)  # the place descriptor's words only
        desc = np.zeros((0, 32), np.uint8) if desc is None else desc
        bow = self.vocabulary.bow(desc)
        angle = self._gravity_angle_deg(T)
        lm_px = np.asarray(lm_px, float).reshape(-1, 2)[:cfg.max_landmarks_per_keyframe]
        lm_desc, kept = self._describe(gray, lm_px, angle)  # kept: indices into lm_px
        lm_world_kept = np.asarray(lm_world, float).reshape(-1, 3)[kept]
        ids_kept = None if lm_ids is None else np.asarray(lm_ids, np.int64).ravel()[kept]

        def query_corners() -> tuple[np.ndarray, np.ndarray]:
            """(pixels (K, 2), descriptors (K, 32)) of the query: the same detector as the front-end's
            (Shi–Tomasi), denser, so the corners an older keyframe's landmarks sit on are found again, with the
            front-end's own tracks. Computed only once a candidate passes the place score (on V1_02, 230 of 278
            keyframes have one)."""
            dense = cv2.goodFeaturesToTrack(gray, cfg.query_corners, 0.001, cfg.query_min_distance_px)
            query_px = np.zeros((0, 2)) if dense is None else dense.reshape(-1, 2).astype(float)
            tracks = None if track_px is None else np.asarray(track_px, float).reshape(-1, 2)
            if tracks is not None and len(tracks):
                if len(query_px):  # a corner on a tracked corner would fail the ratio test against itself
                    d = cKDTree(tracks).query(query_px)[0]
                    query_px = query_px[d * d > 4.0]
                query_px = np.concatenate([tracks, query_px])
            q_desc, kept = self._describe(gray, query_px, angle)
            return query_px[kept], q_desc

        segment = int(segment) + self._segment_offset
        prev = self.keyframes[-1] if self.keyframes else None
        same_segment = prev is not None and len(self.keyframes) > self._run_start and prev.segment == segment
        if not same_segment:  # a run's first keyframe, or the VIO lost track: a new frame until a loop relates it
            self._frame[segment] = max(self._frame.values(), default=-1) + 1
            self._segment_start_key = key
        path = 0.0 if prev is None else prev.path_m + (
            0.0 if key == self._run_start else float(np.linalg.norm(T[:3, 3] - prev.T_odom_body[:3, 3])))
        kf = _Keyframe(key, int(t_ns), T, path, lm_desc, lm_world_kept, segment, bow, ids_kept)
        self.graph.add_node(key, T)
        if prev is not None:
            d = float(np.linalg.norm(T[:3, 3] - prev.T_odom_body[:3, 3]))
            self.graph.add_odometry(prev.key, key, EdgeNoise(
                max(cfg.odom_sigma_min_m, cfg.odom_sigma_rel * d), max(cfg.odom_sigma_min_m, cfg.odom_sigma_rel * d),
                cfg.odom_yaw_sigma_rad + cfg.odom_yaw_sigma_rad_per_m * d) if same_segment else UNRELATED)
        self.keyframes.append(kf)
        self.stats.keyframes += 1
        if window is not None and cfg.refine_from_window:
            self._refine(window, segment)
        event = self._detect(kf, query_corners, bow)
        self.db.add(key, bow)
        self._prev_bow = bow
        self.causal.append((int(t_ns), self.map_from_odom()))
        self.stats.seconds_total += time.perf_counter() - t0
        return event

    def _refine(self, window: WindowEstimate, segment: int) -> None:
        """Take the smoother's current estimates for this segment's keyframes still in its window: their poses
        (the odometry edges between two refined keyframes are re-measured) and their landmarks by track id. What a
        keyframe holds when it leaves the window is the best estimate the VIO ever had of it."""
        if not len(window.keyframe_t_ns):
            return
        t_oldest = int(window.keyframe_t_ns.min())
        pose_at = {int(t): T for t, T in zip(window.keyframe_t_ns, window.T_world_body, strict=True)}
        ids = window.landmark_ids
        refined = []
        for kf in reversed(self.keyframes[self._run_start:]):
            if kf.t_ns < t_oldest or kf.segment != segment:
                break
            T = pose_at.get(kf.t_ns)
            if T is not None:
                kf.T_refined = np.asarray(T, float)
                refined.append(kf)
            if kf.lm_ids is not None and len(kf.lm_ids) and len(ids):
                j = np.clip(np.searchsorted(ids, kf.lm_ids), 0, len(ids) - 1)
                hit = ids[j] == kf.lm_ids
                kf.lm_world[hit] = window.landmarks_world_m[j[hit]]
        for kf in refined:  # each refined keyframe's edge from its predecessor, both poses now current
            prev = self.keyframes[kf.key - 1] if kf.key > self._run_start else None
            if prev is not None and prev.segment == segment and prev.T_refined is not None:
                self.graph.refine_odometry(prev.key, kf.key, prev.T_refined, kf.T_refined)

    # --- detection -----------------------------------------------------------------------------------------------
    def _gravity_angle_deg(self, T_odom_body: np.ndarray) -> float:
        """Orientation for every descriptor of this image: the image direction of gravity at the centre (so
        descriptors of a revisit agree whatever the camera's roll, without each corner's own orientation)."""
        R_world_cam = T_odom_body[:3, :3] @ self.T_body_cam[:3, :3]
        g = R_world_cam.T @ np.array([0.0, 0.0, -1.0])
        return float(np.degrees(np.arctan2(g[1], g[0])))

    def _describe(self, gray: np.ndarray, px: np.ndarray, angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """Descriptors at the given pixels (finest level, one orientation): (descriptors (K, 32), the indices (K,)
        of the pixels they belong to; pixels too near the border have none)."""
        if len(px) == 0:
            return np.zeros((0, 32), np.uint8), np.zeros(0, np.int64)
        kps = [cv2.KeyPoint(float(x), float(y), 31.0, angle_deg, 0, 0, i) for i, (x, y) in enumerate(px)]
        kps, desc = self.orb.compute(gray, kps)
        if desc is None or not kps:
            return np.zeros((0, 32), np.uint8), np.zeros(0, np.int64)
        return desc, np.array([k.class_id for k in kps], np.int64)

    def _detect(self, kf: _Keyframe, query_corners: Callable[[], tuple[np.ndarray, np.ndarray]],
                bow) -> LoopEvent | None:
        cfg = self.config
        # Candidates: this segment's keyframes older than min_age_s, and every keyframe of the earlier segments
        # (and of a loaded map): across a lost segment even the last view before it is a revisit to find.
        newest_ok = kf.t_ns - int(cfg.min_age_s * 1e9)
        max_key = self._segment_start_key - 1 if self._segment_start_key > 0 else None
        for old in reversed(self.keyframes[self._segment_start_key:-1]):
            if old.t_ns <= newest_ok:
                max_key = old.key
                break
        if max_key is None:
            return None
        self.stats.queries += 1
        ref = bow_score(bow, self._prev_bow) if self._prev_bow is not None else 0.0
        threshold = max(cfg.min_score, cfg.min_score_ratio * ref)
        index = len(self.keyframes) - 1
        self._recent = [v for v in self._recent if index - v.query_index <= cfg.consistency_keyframes]
        desc = norm = None
        for cand_key, score in self.db.query(bow, max_key=max_key, top=cfg.candidates):
            if score < threshold:
                self.stats.reject("score")
                continue
            if desc is None:  # the first candidate worth verifying: the query's own corners
                q_px, desc = query_corners()
                if len(desc) < cfg.min_inliers:
                    self.stats.reject("few query corners")
                    return None
                norm = undistort_points(self.camera, q_px)
            self.stats.candidates += 1
            verified = self._verify(kf, self.keyframes[cand_key], desc, norm, score, index)
            if verified is None:
                continue
            self.stats.verified += 1
            partner = self._consistent(verified)
            self._recent.append(verified)
            if partner is None:
                self.stats.reject("awaiting consistency")
                return None
            return self._accept(partner, verified)
        return None

    def _predicted(self, q: _Keyframe, c: _Keyframe) -> np.ndarray:
        """The query's body pose in the candidate's odom frame as the odometry (and earlier loops) have it: the VIO
        pose itself within a segment, else through both keyframes' current map corrections."""
        if q.segment == c.segment:
            return q.T_odom_body
        return np.linalg.inv(self.graph.map_from_odom(c.key)) @ self.graph.map_from_odom(q.key) @ q.T_odom_body

    def _verify(self, q: _Keyframe, c: _Keyframe, desc: np.ndarray, norm: np.ndarray, score: float,
                index: int) -> _Verified | None:
        cfg = self.config
        frames = (self._frame[q.segment], self._frame[c.segment])
        guided = frames[0] == frames[1]
        min_inliers = cfg.min_inliers if guided else max(cfg.min_inliers, cfg.unguided_min_inliers)
        if len(desc) == 0 or (guided and len(c.lm_desc) < min_inliers):
            self.stats.reject("few landmarks")
            return None
        T_pred = self._predicted(q, c)
        lm_desc, lm_world = c.lm_desc, c.lm_world
        project = guided
        if not guided:
            # The candidate's neighbours in its segment see the same place: match their landmarks too. A match
            # across these frames verified a moment ago (awaiting its consistent second) is a hypothesis of how the
            # frames stand: with it, this query is matched as a guided one is.
            near_kfs = [k for k in self.keyframes[max(c.key - 2, 0):c.key + 3] if k.segment == c.segment]
            lm_desc = np.concatenate([k.lm_desc for k in near_kfs])
            lm_world = np.concatenate([k.lm_world for k in near_kfs])
            hyp = next((v for v in reversed(self._recent) if v.frames == frames and v.T_map_matched is not None),
                       None)
            if hyp is not None:
                G = shift_4dof(hyp.T_map_matched, hyp.T_map_query)
                T_pred = np.linalg.inv(self.graph.map_from_odom(c.key)) @ G @ self.graph.map_from_odom(q.key) @ \
                    q.T_odom_body
                project = True
        ham = _hamming(lm_desc, desc).astype(float)
        lm_idx = np.arange(len(lm_desc))
        if project:
            # Guided matching: each of the candidate's landmarks, projected with the query's predicted pose (the
            # drift since the candidate is bounded), looks for its corner among the query corners within
            # guided_radius_px, by descriptor (ratio test among those); a query corner claimed by several landmarks
            # keeps the closest.
            T_cam_odom = np.linalg.inv(T_pred @ self.T_body_cam)
            pc = lm_world @ T_cam_odom[:3, :3].T + T_cam_odom[:3, 3]
            front = pc[:, 2] > 0.1
            if np.count_nonzero(front) < min_inliers:
                self.stats.reject("few matches")
                return None
            pred = pc[front, :2] / pc[front, 2:3]
            lm_idx = np.flatnonzero(front)
            near = _within(pred, norm, cfg.guided_radius_px / self.focal_px)
            ham = ham[lm_idx]
            ham[~near] = np.inf
            order = np.argsort(ham, axis=1)[:, :2]
            rows = np.arange(len(lm_idx))
            d1 = ham[rows, order[:, 0]]
            d2 = ham[rows, order[:, 1]] if ham.shape[1] > 1 else np.full(len(rows), np.inf)
        else:
            # Unguided (no known relation between the frames): the ratio test over every query corner, its second
            # best among corners away from the best (dense corners a few pixels apart describe the same spot).
            rows = np.arange(len(lm_idx))
            j1 = np.argmin(ham, axis=1)
            d1 = ham[rows, j1]
            apart = ~_within(norm[j1], norm, 8.0 / self.focal_px, inclusive=True)
            d2 = np.where(apart, ham, np.inf).min(axis=1)
            order = j1[:, None]
        ok = (d1 <= cfg.max_hamming) & (d1 < cfg.match_ratio * d2)
        best: dict[int, tuple[float, int]] = {}
        for r in np.flatnonzero(ok):
            j = int(order[r, 0])
            if j not in best or d1[r] < best[j][0]:
                best[j] = (float(d1[r]), int(lm_idx[r]))
        if len(best) < min_inliers:
            self.stats.reject("few matches")
            return None
        obj = np.array([lm_world[i] for _, i in best.values()], np.float64)
        img = np.array([norm[j] for j in best], np.float64)
        n_matches = len(best)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, np.eye(3), None, iterationsCount=200 if guided else 1000,
                                                 reprojectionError=cfg.pnp_threshold_px / self.focal_px,
                                                 confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < min_inliers or len(inl) < cfg.min_inlier_ratio * n_matches:
            self.stats.reject("pnp")
            return None
        inl = inl.ravel()
        ok, rvec, tvec = cv2.solvePnP(obj[inl], img[inl], np.eye(3), None, rvec, tvec, True,
                                      cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            self.stats.reject("pnp")
            return None
        T_match = self._body_from_pnp(rvec, tvec)  # the query's body in the candidate's odom estimate
        sigma_m, sigma_yaw = self._pnp_sigmas(obj[inl], img[inl], rvec, tvec)
        if sigma_m > cfg.max_match_sigma_m:
            self.stats.reject("uncertain match")
            return None
        z_m = T_match[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        z_v = q.T_odom_body[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        if np.degrees(np.arccos(np.clip(z_m @ z_v, -1.0, 1.0))) > cfg.max_tilt_deg:
            self.stats.reject("gravity")
            return None
        # The correction this match implies at the query: the predicted pose vs the matched one, both relative to c.
        corr = relative_4dof(T_pred, T_match)
        path = q.path_m - c.path_m
        if guided and (np.linalg.norm(corr[:3]) > cfg.drift_abs_m + cfg.drift_rel * path or
                       abs(np.degrees(corr[3])) > cfg.drift_yaw_deg + cfg.drift_yaw_deg_per_m * path):
            self.stats.reject("drift bound")
            return None
        T_c_q = np.linalg.inv(c.T_measured) @ T_match
        ev = LoopEvent(q.t_ns, q.key, c.key, c.t_ns, T_c_q, len(inl), float(score),
                       float(np.linalg.norm(corr[:3])), float(abs(np.degrees(corr[3]))), sigma_m, sigma_yaw)
        if guided:
            return _Verified(index, ev, corr, frames)
        return _Verified(index, ev, corr, frames, self.graph.map_from_odom(c.key) @ T_match,
                         self.graph.map_from_odom(q.key) @ q.T_odom_body)

    def _body_from_pnp(self, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
        R_cam_odom = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))[0]
        T_odom_cam = np.eye(4)
        T_odom_cam[:3, :3] = R_cam_odom.T
        T_odom_cam[:3, 3] = -R_cam_odom.T @ np.asarray(tvec, float).ravel()
        return T_odom_cam @ self.T_cam_body

    def _pnp_sigmas(self, obj: np.ndarray, img: np.ndarray, rvec: np.ndarray, tvec: np.ndarray
                    ) -> tuple[float, float]:
        """Standard deviations of the matched body position (largest axis) [m] and yaw [rad]: the Gauss–Newton
        covariance of the PnP pose (reprojection Jacobian, noise = the inliers' RMS residual, at least
        ``match_pixel_sigma_px``) carried to the body's position and yaw; it grows as inliers cluster or thin."""
        cfg = self.config
        proj, jac = cv2.projectPoints(obj, rvec, tvec, np.eye(3), None)
        resid_px = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1) * self.focal_px
        sigma_px = max(float(np.sqrt(np.mean(resid_px ** 2))), cfg.match_pixel_sigma_px)
        J = jac[:, :6] * self.focal_px  # d(pixel)/d(rvec, tvec)
        try:
            cov = np.linalg.inv(J.T @ J) * sigma_px ** 2
        except np.linalg.LinAlgError:
            return float("inf"), float("inf")
        x0 = np.concatenate([np.ravel(rvec), np.ravel(tvec)]).astype(float)
        D = np.zeros((4, 6))  # d(position, yaw)/d(rvec, tvec), central differences
        for i in range(6):
            dx = np.zeros(6)
            dx[i] = 1e-6
            Tp, Tm = self._body_from_pnp(*np.split(x0 + dx, 2)), self._body_from_pnp(*np.split(x0 - dx, 2))
            D[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / 2e-6
            D[3, i] = wrap(yaw_of(Tp[:3, :3]) - yaw_of(Tm[:3, :3])) / 2e-6
        C = D @ cov @ D.T
        return float(np.sqrt(max(np.linalg.eigvalsh(C[:3, :3]).max(), 0.0))), float(np.sqrt(max(C[3, 3], 0.0)))

    def _consistent(self, v: _Verified) -> _Verified | None:
        cfg = self.config
        for old in reversed(self._recent):
            if old.query_index == v.query_index or old.frames != v.frames:
                continue
            if abs(old.event.match_t_ns - v.event.match_t_ns) * 1e-9 > cfg.consistency_window_s:
                continue
            if v.T_map_matched is not None:
                # Across frames the two must agree on where the frames stand to each other: the older match's
                # frame shift, applied to this query, lands where this match puts it.
                G = shift_4dof(old.T_map_matched, old.T_map_query)
                d = relative_4dof(G @ v.T_map_query, v.T_map_matched)
            else:
                d = old.correction - v.correction
            if np.linalg.norm(d[:3]) > cfg.consistency_m or abs(np.degrees(wrap(d[3]))) > cfg.consistency_deg:
                continue
            return old
        return None

    def _accept(self, first: _Verified, second: _Verified) -> LoopEvent:
        cfg = self.config
        if second.frames[0] != second.frames[1]:
            self._join(second.event)
        known = {(e.match, e.query) for e in self.events}
        for v in (first, second):
            if (v.event.match, v.event.query) not in known:
                # The match's own uncertainty and a floor for the landmarks' (they were estimated by the VIO).
                s_m = float(np.hypot(cfg.loop_sigma_m, v.event.sigma_m))
                s_yaw = float(np.hypot(cfg.loop_yaw_sigma_rad, v.event.sigma_yaw_rad))
                self.graph.add_loop(v.event.match, v.event.query, v.event.T_match_query, EdgeNoise(s_m, s_m, s_yaw),
                                    self.keyframes[v.event.match].T_measured)
        self.graph.optimise()
        self.events.append(second.event)
        self.stats.accepted += 1
        log.info("loop closed: keyframe %d matched %d (%.1f s earlier, %d inliers, correction %.3f m, %.2f deg)",
                 second.event.query, second.event.match, (second.event.t_ns - second.event.match_t_ns) * 1e-9,
                 second.event.inliers, second.event.correction_m, second.event.correction_deg)
        self._recent = []
        return second.event

    def _join(self, e: LoopEvent) -> None:
        """Relate two frames by the loop ``e``: the newer frame (higher id) moves rigidly (yaw + translation) so
        that the loop holds, and its segments join the older frame."""
        q, c = self.keyframes[e.query], self.keyframes[e.match]
        fq, fc = self._frame[q.segment], self._frame[c.segment]
        T_map_q_matched = self.graph.corrected[c.key] @ e.T_match_query  # the query where the match puts it
        T_map_q_now = self.graph.corrected[q.key]
        if fq > fc:
            moving, into, G4 = fq, fc, shift_4dof(T_map_q_matched, T_map_q_now)
        else:
            moving, into, G4 = fc, fq, shift_4dof(T_map_q_now, T_map_q_matched)
        yaw = yaw_of(G4[:3, :3])
        for kf in self.keyframes:
            if self._frame[kf.segment] == moving:
                self.graph.set_estimate(kf.key, G4 @ self.graph.corrected[kf.key])
        for seg, f in self._frame.items():
            if f == moving:
                self._frame[seg] = into
        self.joins.append(Join(q.t_ns, q.segment, into, float(np.linalg.norm(G4[:3, 3])),
                               float(abs(np.degrees(yaw)))))
        log.info("relocalised: segment %d joined frame %d (shift %.2f m, %.1f deg)", q.segment, into,
                 np.linalg.norm(G4[:3, 3]), abs(np.degrees(yaw)))

    # --- output --------------------------------------------------------------------------------------------------
    def map_from_odom(self) -> np.ndarray:
        """T_map_odom now (4x4): identity until a loop closes."""
        return self.graph.map_from_odom_latest()

    def corrected_keyframes(self) -> list[tuple[int, np.ndarray]]:
        """(t_ns, T_map_body) of every keyframe of this run after the last optimisation."""
        return [(kf.t_ns, self.graph.corrected[kf.key]) for kf in self.keyframes[self._run_start:]]

    @property
    def frames(self) -> int:
        """Frames of this run's keyframes (and a loaded map) not related to each other: 1 when every lost segment
        has re-joined (and the run has localised in a loaded map)."""
        segments = {kf.segment for kf in self.keyframes}
        return len({self._frame[s] for s in segments})

    @property
    def segments(self) -> int:
        """VIO segments among this run's keyframes (1 while the VIO never lost track)."""
        return len({kf.segment for kf in self.keyframes[self._run_start:]})

    @property
    def localised(self) -> bool:
        """This run's newest keyframe is in the frame of the first keyframe (of a loaded map, when one is)."""
        return len(self.keyframes) > self._run_start and self._frame[self.keyframes[-1].segment] == self._frame[
            self.keyframes[0].segment]

    def map_from_odom_at(self, t_ns: np.ndarray) -> list[np.ndarray]:
        """T_map_odom of this run's last keyframe at or before each stamp (identity before the first keyframe)."""
        run = self.keyframes[self._run_start:]
        stamps = np.array([kf.t_ns for kf in run], np.int64)
        per_keyframe = [self.graph.map_from_odom(kf.key) for kf in run]
        index = np.searchsorted(stamps, np.asarray(t_ns, np.int64), side="right") - 1
        return [np.eye(4) if i < 0 else per_keyframe[i] for i in index]

    def report(self) -> dict:
        s = self.stats
        return {"keyframes": s.keyframes, "queries": s.queries, "candidates": s.candidates, "verified": s.verified,
                "loop_closures": s.accepted, "rejected": dict(s.rejected), "frames": self.frames,
                "joins": len(self.joins), "map_keyframes": self._run_start, "localised": self.localised,
                "ms_per_keyframe": 1e3 * s.seconds_total / max(s.keyframes, 1)}


def _within(a: np.ndarray, b: np.ndarray, radius: float, inclusive: bool = False) -> np.ndarray:
    """(M, K) bool: point a[m] (M, 2) lies within ``radius`` of b[k] (K, 2): squared distance < radius² (<= with
    ``inclusive``), found through a k-d tree of b (the pairs near each other are few)."""
    out = np.zeros((len(a), len(b)), bool)
    if not len(a) or not len(b):
        return out
    hits = cKDTree(b).query_ball_point(a, radius * (1.0 + 1e-9))
    rows = np.repeat(np.arange(len(a)), [len(h) for h in hits])
    cols = np.fromiter((j for h in hits for j in h), np.int64, count=len(rows))
    if len(rows):
        d2 = ((a[rows] - b[cols]) ** 2).sum(-1)
        keep = d2 <= radius * radius if inclusive else d2 < radius * radius
        out[rows[keep], cols[keep]] = True
    return out


def _hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M, K) Hamming distances between (M, 32) and (K, 32) uint8 descriptors (as a ±1 bit matrix product)."""
    sa = np.unpackbits(a, axis=1).astype(np.float32) * 2.0 - 1.0
    sb = np.unpackbits(b, axis=1).astype(np.float32) * 2.0 - 1.0
    return np.rint((256.0 - sa @ sb.T) * 0.5).astype(np.int32)
