"""``generate()``: a deterministic synthetic sequence — streamed sensor samples plus full ground truth.

Time: sensor stamps are integer ns starting at ``t0_ns`` (the preset's realistic epoch, or the trajectory's first
stamp when it has one); trajectory time is t_s = (t_ns − t0_ns) · 1e-9. Camera frames are at
t0 + round(k · 1e9 / frame_rate), IMU samples at t0 + round(k · 1e9 / imu_rate), both over [t0, t0 + duration].

Determinism: every random draw comes from ``numpy.random.default_rng([seed, <stream id>, ...])`` — no clock, no
global state — so one (preset, seed, duration, overrides) gives byte-identical samples and files.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.io.groundtruth import write_euroc_state_csv, write_tum_trajectory
from genie4d_core.synth import export
from genie4d_core.synth.imu import ImuData, sample_times_ns, synthesize_imu
from genie4d_core.synth.presets import SynthPreset, get_preset, preset_with_overrides
from genie4d_core.synth.realism import RealismOptions, apply_realism, image_motion_px
from genie4d_core.synth.render import Renderer, RenderOutput
from genie4d_core.synth.scene import ACTION_NAMES, CLASS_TABLE, Scene, SemanticClass, build_scene
from genie4d_core.synth.tracks import PointTracks, TrackRecorder, sample_track_anchors
from genie4d_core.synth.trajectory import SmoothTrajectory, Trajectory, look_mount
from genie4d_core.types import CameraModel, GroundTruthState, ImageFrame, ImuNoise, ImuSample, PoseSample

SENSOR_DEPTH, SENSOR_LABELS, SENSOR_INSTANCES, SENSOR_IMU = "depth", "labels", "instances", "imu"


class ActionSpan(NamedTuple):
    """One discrete action of one dynamic object over [t_start_ns, t_end_ns)."""

    instance_id: int
    action_index: int
    action_name: str
    t_start_ns: int
    t_end_ns: int


@dataclasses.dataclass(frozen=True, eq=False)
class SynthFrame:
    """Everything produced for one camera frame."""

    index: int
    """Frame index k."""
    t_ns: int
    """Stamp [ns]."""
    T_world_cam: np.ndarray
    """(4, 4) camera optical frame in the world."""
    image: np.ndarray | None
    """(H, W) mono8 or (H, W, 3) rgb8 uint8 image (None for geometry-only renders)."""
    depth_m: np.ndarray
    """(H, W) float32 depth z [m], 0 = sky."""
    labels: np.ndarray
    """(H, W) uint8 class ids."""
    instances: np.ndarray
    """(H, W) uint16 instance ids."""
    prim_id: np.ndarray
    """(H, W) int32 primitive ids (-1 = sky)."""


class SyntheticSequence:
    """A synthetic sequence: camera + IMU streams (``iter_samples``), ground truth and file export.

    Nothing is rendered up front: frames are rendered when iterated. IMU data (small) is synthesised once and cached.
    """

    def __init__(self, preset: SynthPreset, seed: int, duration_s: float, trajectory: Trajectory,
                 t0_ns: int, sensor_seed: int | None = None) -> None:
        self.preset = preset
        self.seed = int(seed)
        self.sensor_seed = self.seed if sensor_seed is None else int(sensor_seed)
        """Seed of the sensors' noise (IMU noise and biases, image noise and exposure); the world is ``seed``'s."""
        self.duration_s = float(duration_s)
        self.trajectory = trajectory
        self.t0_ns = int(t0_ns)
        self.camera: CameraModel = preset.camera_model()
        self.imu_noise: ImuNoise = preset.imu_noise
        self.mono = preset.encoding == "mono8"
        self.scene: Scene = build_scene(self.seed, self.duration_s, n_cyclists=preset.n_cyclists,
                                        n_walkers=preset.n_walkers, mono=self.mono)
        self.realism = RealismOptions(self.sensor_seed, preset.exposure_variation, preset.motion_blur,
                                      preset.exposure_time_s, preset.noise_sigma_dn)
        self._renderer: Renderer | None = None
        self._imu: ImuData | None = None
        self._tracks: PointTracks | None = None
        self._frame_t: np.ndarray | None = None

    # ----------------------------------------------------------------- time, poses
    @property
    def duration_ns(self) -> int:
        return round(self.duration_s * 1e9)

    @property
    def class_table(self) -> tuple[SemanticClass, ...]:
        """Semantic classes (id, name, dynamic, colour) of the label images."""
        return CLASS_TABLE

    @property
    def action_names(self) -> tuple[str, ...]:
        return ACTION_NAMES

    @property
    def actions(self) -> list[ActionSpan]:
        """(instance_id, action_index, action_name, t_start_ns, t_end_ns) of every object's actions, by object then
        time; per object the spans tile [t0_ns, t0_ns + duration_ns]."""
        out = []
        for obj in self.scene.objects:
            plan = obj.plan
            for k in range(len(plan.action)):
                t1 = self.duration_ns if k == len(plan.action) - 1 else round(plan.t1_s[k] * 1e9)
                a = int(plan.action[k])
                out.append(ActionSpan(obj.instance_id, a, ACTION_NAMES[a], self.t0_ns + round(plan.t0_s[k] * 1e9),
                                      self.t0_ns + t1))
        return out

    def t_s(self, t_ns: np.ndarray | int) -> np.ndarray:
        """Trajectory time [s] of stamps [ns]."""
        return (np.asarray(t_ns, dtype=np.int64) - self.t0_ns).astype(np.float64) * 1e-9

    def frame_times_ns(self) -> np.ndarray:
        """(F,) int64 camera stamps."""
        if self._frame_t is None:
            self._frame_t = sample_times_ns(self.t0_ns, self.duration_s, self.preset.frame_rate_hz)
            self._frame_t.flags.writeable = False
        return self._frame_t

    def imu_times_ns(self) -> np.ndarray:
        """(K,) int64 IMU stamps."""
        return sample_times_ns(self.t0_ns, self.duration_s, self.preset.imu_rate_hz)

    def T_world_cam(self, t_ns: np.ndarray | int) -> np.ndarray:
        """(T, 4, 4) camera optical frame in the world."""
        return self.trajectory.evaluate(self.t_s(t_ns)).T_world_body @ self.camera.T_body_cam

    # ----------------------------------------------------------------- IMU and states
    def imu(self) -> ImuData:
        """IMU samples at the IMU rate with noise and bias random walks (cached)."""
        if self._imu is None:
            p = self.preset
            self._imu = synthesize_imu(self.trajectory, self.imu_times_ns(), self.t0_ns, noise=self.imu_noise,
                                       seed=self.sensor_seed,
                                       bias_init_std=(p.gyro_bias_init_std_radps, p.accel_bias_init_std_mps2))
        return self._imu

    def states(self) -> list[GroundTruthState]:
        """Body state at every IMU stamp: pose (quat w x y z), world velocity, true biases."""
        imu = self.imu()
        st = self.trajectory.evaluate(self.t_s(imu.t_ns))
        q_xyzw = st.quat_world_body_xyzw
        q_wxyz = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], axis=1)
        return [GroundTruthState(int(imu.t_ns[k]), st.p_world_m[k], q_wxyz[k], st.v_world_mps[k],
                                 imu.gyro_bias_radps[k], imu.accel_bias_mps2[k]) for k in range(len(imu))]

    def body_poses(self) -> list[PoseSample]:
        """Body (IMU) poses in the world at the IMU stamps (quat x y z w)."""
        t = self.imu_times_ns()
        st = self.trajectory.evaluate(self.t_s(t))
        q = st.quat_world_body_xyzw
        return [PoseSample(int(t[k]), st.p_world_m[k], q[k], "world", "body") for k in range(len(t))]

    def camera_poses(self) -> list[PoseSample]:
        """Camera optical frame poses in the world at the frame stamps (quat x y z w)."""
        from genie4d_core.geometry.so3_batch import matrix_to_quat_xyzw

        t = self.frame_times_ns()
        T = self.T_world_cam(t)
        q = matrix_to_quat_xyzw(T[:, :3, :3])
        return [PoseSample(int(t[k]), T[k, :3, 3].copy(), q[k], "world", self.camera.frame_id) for k in range(len(t))]

    # ----------------------------------------------------------------- rendering
    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            self._renderer = Renderer(self.scene, self.camera, mono=self.mono,
                                      distortion_method=self.preset.distortion_method, near_m=self.preset.near_m)
        return self._renderer

    def _motion_px(self, t_s: float, out: RenderOutput) -> np.ndarray:
        st = self.trajectory.evaluate(t_s)
        T_bc = self.camera.T_body_cam
        R_bc, t_bc = T_bc[:3, :3], T_bc[:3, 3]
        R_wb, w_b = st.R_world_body[0], st.omega_body_radps[0]
        v_cam_world = st.v_world_mps[0] + R_wb @ np.cross(w_b, t_bc)
        R_wc = R_wb @ R_bc
        d = out.depth_m[::8, ::8]
        d = d[d > 0]
        depth = float(np.median(d)) if d.size else 10.0
        return image_motion_px(self.camera.fx, self.camera.fy, R_bc.T @ w_b, R_wc.T @ v_cam_world, depth,
                               self.preset.exposure_time_s)

    def render_frame(self, index: int, *, with_image: bool = True) -> SynthFrame:
        """Render camera frame ``index`` (image with realism applied, depth, labels, instances)."""
        t_ns = int(self.frame_times_ns()[index])
        t_s = float(self.t_s(t_ns))
        T_wc = self.T_world_cam(t_ns)[0]
        out = self.renderer.render(t_s, T_wc, with_image=with_image)
        image = None
        if with_image and out.image is not None:
            motion = self._motion_px(t_s, out) if self.realism.motion_blur else np.zeros(2)
            image = apply_realism(out.image, frame_index=index, t_s=t_s, motion_px=motion, options=self.realism)
        return SynthFrame(index, t_ns, T_wc, image, out.depth_m, out.labels, out.instances, out.prim_id)

    def iter_frames(self, *, with_image: bool = True) -> Iterator[SynthFrame]:
        """Render every frame in time order (one in memory at a time)."""
        for k in range(len(self.frame_times_ns())):
            yield self.render_frame(k, with_image=with_image)

    def _track_recorder(self) -> TrackRecorder:
        p = self.preset
        anchors = sample_track_anchors(self.scene, self.seed, p.n_static_track_points, p.n_track_points_per_object)
        return TrackRecorder(self.scene, anchors, self.camera, self.frame_times_ns(), p.near_m)

    def iter_samples(self, sensors: Iterable[str] | None = None, *, frames_dir: str | Path | None = None
                     ) -> Iterator[ImuSample | ImageFrame]:
        """Time-ordered ImuSample and ImageFrame stream (IMU first at equal stamps; per frame: image, depth,
        labels, instances). ``sensors`` selects streams by name (``imu``, the image sensor ``cam0``/``rgb``,
        ``depth``, ``labels``, ``instances``; default all). With ``frames_dir``, each frame's depth/labels/instances
        are also written there as ``<t_ns>.npz`` (the ``gt/frames`` format) while iterating, and the point tracks
        are recorded from the same renders."""
        names = self.sensor_names()
        chosen = set(names if sensors is None else sensors)
        unknown = sorted(chosen - set(names))
        if unknown:
            raise ConfigError(f"unknown sensor(s) {', '.join(unknown)}; this sequence has {', '.join(names)}")
        want_imu = SENSOR_IMU in chosen
        want_img = self.preset.image_sensor in chosen
        want_frames = bool(chosen - {SENSOR_IMU}) or frames_dir is not None
        imu = self.imu() if want_imu else None
        imu_t = imu.t_ns if imu is not None else np.zeros(0, np.int64)
        frame_t = self.frame_times_ns() if want_frames else np.zeros(0, np.int64)
        recorder = self._track_recorder() if frames_dir is not None and self._tracks is None else None
        writer = export.FrameWriter(frames_dir) if frames_dir is not None else None
        i = 0
        fid = self.camera.frame_id
        try:
            for k, t_frame in enumerate(frame_t):
                while i < len(imu_t) and imu_t[i] <= t_frame:
                    yield imu.sample(i)  # type: ignore[union-attr]
                    i += 1
                f = self.render_frame(k, with_image=want_img)
                t = int(t_frame)
                if writer is not None:
                    writer.submit(t, f.depth_m, f.labels, f.instances)
                if recorder is not None:
                    recorder.add(k, float(self.t_s(t)), f.T_world_cam, f.depth_m, f.prim_id)
                if want_img:
                    yield ImageFrame(t, f.image, self.preset.encoding, self.preset.image_sensor, fid)
                if SENSOR_DEPTH in chosen:
                    yield ImageFrame(t, f.depth_m, "32FC1", SENSOR_DEPTH, fid)
                if SENSOR_LABELS in chosen:
                    yield ImageFrame(t, f.labels, "mono8", SENSOR_LABELS, fid)
                if SENSOR_INSTANCES in chosen:
                    yield ImageFrame(t, f.instances, "mono16", SENSOR_INSTANCES, fid)
            while i < len(imu_t):
                yield imu.sample(i)  # type: ignore[union-attr]
                i += 1
        finally:
            if writer is not None:
                writer.close()
        if recorder is not None and recorder.complete:
            self._tracks = recorder.result()

    def sensor_names(self) -> tuple[str, ...]:
        return (SENSOR_IMU, self.preset.image_sensor, SENSOR_DEPTH, SENSOR_LABELS, SENSOR_INSTANCES)

    # ----------------------------------------------------------------- tracks and files
    def tracks(self) -> PointTracks:
        """Ground-truth 3D point tracks at the frame stamps (geometry-only render pass on first call, then cached)."""
        if self._tracks is None:
            rec = self._track_recorder()
            for f in self.iter_frames(with_image=False):
                rec.add(f.index, float(self.t_s(f.t_ns)), f.T_world_cam, f.depth_m, f.prim_id)
            self._tracks = rec.result()
        return self._tracks

    def describe(self) -> dict:
        """JSON-ready description: preset, seed, timing, camera, IMU noise, classes, actions, objects."""
        cam = self.camera
        return {
            "format_version": 1,
            "generator": "genie4d_core.synth",
            "preset": dataclasses.asdict(self.preset),
            "seed": self.seed,
            "sensor_seed": self.sensor_seed,
            "duration_s": self.duration_s,
            "t0_ns": self.t0_ns,
            "n_frames": len(self.frame_times_ns()),
            "n_imu": len(self.imu_times_ns()),
            "frame_rate_hz": self.preset.frame_rate_hz,
            "imu_rate_hz": self.preset.imu_rate_hz,
            "image_sensor": self.preset.image_sensor,
            "encoding": self.preset.encoding,
            "depth_zero_means": "no surface (sky)",
            "world_frame": "z up, gravity (0, 0, -9.81) m/s^2",
            "camera": {"name": cam.name, "width": cam.width, "height": cam.height, "fx": cam.fx, "fy": cam.fy,
                       "cx": cam.cx, "cy": cam.cy, "distortion_model": cam.distortion_model,
                       "distortion": list(cam.distortion), "T_body_cam": cam.T_body_cam, "frame_id": cam.frame_id},
            "imu_noise": dataclasses.asdict(self.imu_noise),
            "trajectory": type(self.trajectory).__name__,
            **self.scene.describe(),
        }

    def write_ground_truth(self, out_dir: str | Path, *, frames: bool = True) -> dict[str, Path]:
        """Write ``out_dir/gt/`` (see ``export.GT_README``, also written as ``gt/README.md``). With frames=False the
        per-frame depth/labels/instances are not written (e.g. because ``iter_samples(frames_dir=...)`` did)."""
        gt = Path(out_dir) / "gt"
        gt.mkdir(parents=True, exist_ok=True)
        paths: dict[str, Path] = {}
        state_csv = gt / "state_groundtruth.csv"
        write_euroc_state_csv(state_csv, self.states())
        paths["state_groundtruth"] = state_csv
        write_tum_trajectory(gt / "groundtruth_body_tum.txt", self.body_poses())
        paths["groundtruth_body_tum"] = gt / "groundtruth_body_tum.txt"
        write_tum_trajectory(gt / "groundtruth_camera_tum.txt", self.camera_poses())
        paths["groundtruth_camera_tum"] = gt / "groundtruth_camera_tum.txt"
        paths["actions"] = export.write_actions_csv(gt / "actions.csv", self.actions)
        paths["scene"] = export.write_json(gt / "scene.json", self.describe())
        if frames:
            rec = self._track_recorder() if self._tracks is None else None
            with export.FrameWriter(gt / "frames") as writer:
                for f in self.iter_frames(with_image=False):
                    writer.submit(f.t_ns, f.depth_m, f.labels, f.instances)
                    if rec is not None:
                        rec.add(f.index, float(self.t_s(f.t_ns)), f.T_world_cam, f.depth_m, f.prim_id)
            if rec is not None:
                self._tracks = rec.result()
            paths["frames"] = gt / "frames"
        tr = self.tracks()
        paths["tracks"] = export.write_npz_deterministic(
            gt / "tracks.npz", t_ns=tr.t_ns, p_world_m=tr.p_world_m, uv_px=tr.uv_px, depth_m=tr.depth_m,
            visible=tr.visible, instance_id=tr.instance_id, label=tr.label, prim_id=tr.prim_id,
            object_index=tr.object_index)
        paths["readme"] = export.write_readme(gt)
        return paths


def generate(preset: str | SynthPreset, seed: int, duration_s: float, trajectory: Trajectory | None = None,
             sensor_seed: int | None = None, **overrides: object) -> SyntheticSequence:
    """A synthetic sequence of ``duration_s`` seconds.

    preset: a name in ``PRESETS`` (``euroc``, ``tum-dynamic``, ``phone``) or a SynthPreset; overrides: SynthPreset
    fields to replace (e.g. ``distort=False, resolution_scale=0.5``). trajectory: the body trajectory (default: a
    seeded SmoothTrajectory from the preset's ``traj_*`` fields, looking at the north façade). When the trajectory has
    an absolute origin (``t0_ns``, e.g. a SplineTrajectory from a file) the stamps start there unless ``t0_ns`` is
    overridden. ``sensor_seed``: another draw of the sensors' noise in the same world (a later run through the same
    place); default ``seed``. Raises ConfigError for an unknown preset/field, a bad value or a too-short trajectory.
    """
    p = get_preset(preset) if isinstance(preset, str) else preset
    if not isinstance(p, SynthPreset):
        raise ConfigError(f"preset must be a preset name or a SynthPreset, got {type(preset).__name__}")
    p = preset_with_overrides(p, **overrides)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    if not duration_s > 0:
        raise ConfigError(f"duration_s must be positive, got {duration_s!r}")
    if trajectory is None:
        trajectory = SmoothTrajectory.random(
            int(seed), center_m=p.traj_center_m, amplitude_m=p.traj_amplitude_m,
            angle_mean_rad=p.traj_angle_mean_rad, angle_amplitude_rad=p.traj_angle_amplitude_rad,
            period_range_s=p.traj_period_range_s, R_look_body=look_mount(p.T_body_cam[:3, :3]),
            still_s=p.traj_still_s, ramp_s=p.traj_ramp_s)
    else:
        traj_duration = getattr(trajectory, "duration_s", None)
        if traj_duration is not None and duration_s > traj_duration + 1e-9:
            raise ConfigError(f"duration_s={duration_s} is longer than the trajectory ({traj_duration:.6f} s)")
    t0 = p.t0_ns
    traj_t0 = getattr(trajectory, "t0_ns", None)
    if traj_t0 is not None and "t0_ns" not in overrides:
        t0 = int(traj_t0)
    if sensor_seed is not None and (isinstance(sensor_seed, bool) or not isinstance(sensor_seed, (int, np.integer))
                                    or sensor_seed < 0):
        raise ConfigError(f"sensor_seed must be a non-negative integer, got {sensor_seed!r}")
    return SyntheticSequence(p, int(seed), float(duration_s), trajectory, t0, sensor_seed)
