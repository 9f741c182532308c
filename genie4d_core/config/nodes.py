"""Settings of each node, one frozen dataclass per node (the ``ros__parameters`` of ``config/*.yaml``).

Field names are the ROS parameter names; a nested group (``VigsSlamSettings.map``) gives dotted names
(``map.enable``). Units are in the ``unit`` metadata (shown in ``ros2 param describe``) and in the names where the
project's convention puts them (``_s``, ``_hz``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from genie4d_core.config.loop_closure import LoopClosureConfig
from genie4d_core.config.mapping_profiles import MAPPING_PROFILES
from genie4d_core.config.runners import RunnerConfig
from genie4d_core.config.schema import setting
from genie4d_core.types import ImuNoise

_NOISE = ImuNoise()


@dataclass(frozen=True)
class IngestSettings:
    """``ingest`` node: bag replay or the live capture server."""

    source: str = setting("bag", choices=("bag", "camera", "capture"))
    """Input kind: 'bag' replays a recording; 'camera' reads an OpenCV device index or a video file (images only,
    no IMU); 'capture' runs the phone/desktop capture server."""
    path: str = setting("")
    """bag: recording to replay (bag, .mcap, rosbag2/ASL/TUM folder); camera: device (/dev/video0) or video file."""
    camera_hfov_deg: float = setting(60.0, unit="deg", min=1.0, max=179.0)
    """camera: horizontal field of view of the assumed pinhole when no camera_calibration is given."""
    camera_calibration: str = setting("")
    """camera: EuRoC-style sensor.yaml with the intrinsics (empty = pinhole from camera_hfov_deg, logged)."""
    rate: float = setting(1.0, unit="x real time", min=0.01, max=100.0)
    """Replay speed."""
    loop: bool = setting(False)
    """Restart at the end of the recording (stamps keep increasing)."""
    start_offset_s: float = setting(0.0, unit="s", min=0.0, max=1e6)
    """Skip this many seconds at the start of the recording."""
    publish_clock: bool = setting(True)
    """Publish /clock from the source stamps (for use_sim_time consumers)."""
    image_queue_depth: int = setting(4, min=1, max=100)
    """Images buffered before the oldest is dropped (the IMU is never queued behind images)."""
    wait_for_subscribers: int = setting(0, min=0, max=100)
    """Before replaying, wait until this many subscribers listen to the IMU and image topics."""
    wait_for_recorded_topics: str = setting("")
    """Before replaying, also wait until the node named 'recorder' subscribes to each of these comma-separated
    topics (output topics of the graph: a recorder discovers a publisher only seconds after it appears on a busy
    machine, and the recording would miss the first outputs)."""
    wait_timeout_s: float = setting(10.0, unit="s", min=0.0, max=3600.0)
    """Give up waiting for subscribers after this long."""
    wait_for_ready_nodes: str = setting("")
    """Before replaying, wait until each of these comma-separated nodes reports 'ready' on genie4d/node_state
    (models loaded); a node still not ready after ready_timeout_s ends the replay before it starts, with an error
    naming it. Empty = start at once (a live source always starts at once and late nodes join)."""
    ready_timeout_s: float = setting(180.0, unit="s", min=0.0, max=3600.0)
    """Longest wait for wait_for_ready_nodes."""
    drain_timeout_s: float = setting(30.0, unit="s", min=0.0, max=3600.0)
    """After the replay, wait up to this long for the wait_for_ready_nodes to finish what they received (no pending
    input and no counter change for 1 s on genie4d/node_state) before the node exits: the last keyframes still give
    outputs on a slow machine. 0 = exit at once."""
    exit_when_done: bool = setting(True)
    """Shut the node down when the replay ends."""
    base_frame: str = setting("base_link")
    """Body frame."""
    imu_frame: str = setting("imu_link")
    """IMU frame (published in the Imu header)."""
    camera_frame: str = setting("camera_optical_frame")
    """Camera optical frame."""
    capture_host: str = setting("127.0.0.1")
    """capture: interface to bind (0.0.0.0 exposes the server to the network)."""
    capture_port: int = setting(8765, min=0, max=65535)
    """capture: TCP port (0 = any free port)."""
    capture_token: str = setting("")
    """capture: pairing token (empty = random, printed)."""
    capture_tls: bool = setting(False)
    """capture: serve https/wss (needed by phones)."""
    capture_cert: str = setting("")
    """capture: PEM certificate (empty = self-signed)."""
    capture_key: str = setting("")
    """capture: PEM key of capture_cert."""
    capture_tls_dir: str = setting("out/capture_tls")
    """capture: where a self-signed certificate is written."""
    capture_max_sessions: int = setting(1, min=1, max=64)
    """capture: concurrent sessions."""
    capture_max_frame_bytes: int = setting(8 * 1024 * 1024, unit="B", min=1024, max=1 << 30)
    """capture: largest WebSocket message."""
    capture_stamps: str = setting("host", choices=("host", "device"))
    """capture: 'host' (device stamps aligned to the host clock) or 'device' stamps."""
    capture_blur_faces: bool = setting(False)
    """capture: blur faces before publishing."""
    capture_record_dir: str = setting("")
    """capture: record sessions to MCAP here (empty = store nothing)."""
    capture_retention_max_age_s: float = setting(7 * 24 * 3600.0, unit="s", min=0.0, max=1e9)
    """capture: delete recordings older than this (0 = no limit)."""
    capture_retention_max_bytes: int = setting(10 * 1024**3, unit="B", min=0, max=1 << 50)
    """capture: keep at most this many bytes of recordings, oldest deleted first (0 = no limit)."""
    capture_exit_after_sessions: int = setting(0, min=0, max=1_000_000)
    """capture: shut down after this many sessions ended (0 = serve forever)."""


@dataclass(frozen=True)
class MapSettings:
    """``vigs_slam`` Gaussian mapping of keyframes (``genie4d/map``), in a background process fed by a thread."""

    enable: bool = setting(True)
    """Map keyframes into the Gaussian map and publish genie4d/map."""
    depth: str = setting("dense_ba", choices=("landmarks", "dense_ba"))
    """Depth that seeds and supervises the map: 'dense_ba' (DROID-style dense BA depth + confidence with the
    profile's dense-BA settings, ~0.17 s per mapped keyframe on one thread; keyframes without confident depth, and
    the first one, fall back to the landmarks) or 'landmarks' (the VIO's triangulated landmarks projected into the
    keyframe: sparse and cheap, a poorer map)."""
    profile: str = setting("online", choices=tuple(MAPPING_PROFILES))
    """Named mapping preset (``genie4d_core.config.mapping_profiles``) whose dense-BA and mapper settings the on-line
    map uses, under the resolution, steps and cap below."""
    min_landmarks: int = setting(10, min=0, max=100_000)
    """A keyframe is queued for mapping only with at least this many VIO landmarks in front of the camera."""
    downscale: int = setting(8, min=1, max=32)
    """Mapping resolution = image resolution / downscale (cost is about linear in rendered pixels)."""
    iters_per_keyframe: int = setting(1, min=0, max=200)
    """Mapper optimisation steps after each mapped keyframe."""
    background_iters_per_keyframe: int = setting(30, min=0, max=10_000)
    """Most background steps after each mapped keyframe, on keyframes drawn from the whole map, run while no
    keyframe waits (the fitting an off-line run leaves to its final refinement; a busy machine gets fewer)."""
    keyframe_stride: int = setting(2, min=1, max=1000)
    """Queue every N-th keyframe for mapping (dense BA + mapper run on those only)."""
    queue_depth: int = setting(2, min=1, max=100)
    """Keyframes waiting for the mapper; when full the oldest is dropped (counted), odometry never waits."""
    max_gaussians: int = setting(20_000, min=100, max=10_000_000)
    """Hard cap on the map size."""
    publish_period_s: float = setting(2.0, unit="s", min=0.1, max=3600.0)
    """genie4d/map is republished at most this often, and only when the map changed."""
    threads: int = setting(1, min=1, max=64)
    """torch intra-op threads of the mapping process (keep the VIO's core free)."""


@dataclass(frozen=True)
class LoopClosureSettings(LoopClosureConfig):
    """``vigs_slam`` loop closure (``loop_closure.*``): the core settings
    (:class:`~genie4d_core.config.loop_closure.LoopClosureConfig`, one definition) plus the node's own. Runs in a niced
    child process beside the odometry; publishes ``/tf`` map -> odom, ``genie4d/map_path`` and
    ``genie4d/loop_closures``."""

    enable: bool = setting(False)
    """Close loops: place recognition over the keyframes, a 4-DoF pose graph, the correction as map -> odom."""
    map_frame: str = setting("map")
    """Parent of the correction (REP-105: map -> odom; the odometry itself stays continuous in odom)."""
    queue_depth: int = setting(8, min=1, max=1000)
    """Keyframes waiting for the loop worker; when full the oldest is dropped (counted; the graph joins the
    neighbours of a dropped keyframe), odometry never waits."""
    map_path: str = setting("")
    """A place map saved by ``~/save_map`` (or ``genie4d eval vio --save-map``): localise in it; ``map`` is then the
    saved map's frame, and map -> odom is the identity until the first match into it. Empty: a new map."""


@dataclass(frozen=True)
class VigsSlamSettings:
    """``vigs_slam`` node: metric VIO, keyframes and the Gaussian map."""

    odom_frame: str = setting("odom")
    """Fixed frame of the odometry (parent of genie4d/odometry and of the TF)."""
    base_frame: str = setting("base_link")
    """Body frame (the IMU frame)."""
    imu_frame: str = setting("imu_link")
    """IMU frame of the camera mount in /tf_static."""
    gyro_noise_density: float = setting(_NOISE.gyro_noise_density, unit="rad/s/sqrt(Hz)", min=0.0, max=10.0)
    """Gyroscope white-noise density (continuous time)."""
    gyro_random_walk: float = setting(_NOISE.gyro_random_walk, unit="rad/s^2/sqrt(Hz)", min=0.0, max=10.0)
    """Gyroscope bias random walk."""
    accel_noise_density: float = setting(_NOISE.accel_noise_density, unit="m/s^2/sqrt(Hz)", min=0.0, max=100.0)
    """Accelerometer white-noise density (continuous time)."""
    accel_random_walk: float = setting(_NOISE.accel_random_walk, unit="m/s^3/sqrt(Hz)", min=0.0, max=100.0)
    """Accelerometer bias random walk."""
    imu_rate_hz: float = setting(_NOISE.rate_hz, unit="Hz", min=1.0, max=100_000.0)
    """IMU sample rate."""
    path_length: int = setting(2000, min=1, max=10_000_000)
    """Poses kept in genie4d/path."""
    imu_rate_odometry: bool = setting(False)
    """Also publish genie4d/odometry_imu at IMU rate."""
    imu_wait_s: float = setting(0.2, unit="s", min=0.0, max=10.0)
    """Longest wait for IMU samples covering an image: an image the IMU does not cover yet is processed once images
    have kept arriving for this long (clock time) after the newest IMU sample did (the VIO then bridges the IMU
    dropout)."""
    mount_timeout_s: float = setting(3.0, unit="s", min=0.0, max=600.0)
    """Wait this long after the first image for the camera mount on /tf_static before assuming camera = IMU frame."""
    trajectory_path: str = setting("")
    """Write the TUM trajectory (and the map PLY beside it) here on shutdown; empty = do not write."""
    odometry_covariance: bool = setting(True)
    """Fill the Odometry pose/twist covariance from the smoother marginals (false: the 'unknown' fallback)."""
    covariance_keyframe_stride: int = setting(3, min=1, max=1000)
    """Take the smoother marginal at every N-th keyframe (20–40 ms each on 2 cores, after that keyframe's odometry is
    published); the poses in between are IMU-propagated from it, which over-states their uncertainty (vision since
    the marginal is ignored)."""
    map: MapSettings = field(default_factory=MapSettings)
    """Gaussian mapping."""
    loop_closure: LoopClosureSettings = field(default_factory=LoopClosureSettings)
    """Loop closure and the map frame."""


@dataclass(frozen=True)
class Semantic4DSettings(RunnerConfig):
    """``semantic4d`` node: the runner's settings (:class:`~genie4d_core.config.runners.RunnerConfig`, one
    definition) plus the node's own."""

    nice: int = setting(5, min=0, max=19)
    """Niceness added to the process at start-up, before torch is imported (0 = same priority as the odometry).
    5 gives the odometry 3x this node's CPU share when both compete; 19 (a 1.5 % share) starves the inference, and
    even the model loading, as soon as another process loads the CPU."""
    queue_size: int = setting(1, min=1, max=100)
    """Keyframes waiting for inference; beyond it the oldest is dropped (counted), so a node that falls behind
    works on the newest keyframe."""
    odom_frame: str = setting("odom")
    """Frame of the published points (the keyframe pose's parent)."""


@dataclass(frozen=True)
class WorldModelSettings:
    """``world_model`` node: latent actions and rollouts from 4D points and action tokens."""

    nice: int = setting(5, min=0, max=19)
    """Niceness added to the process at start-up (0 = same priority as the odometry; see Semantic4DSettings.nice)."""
    pending_tokens: int = setting(8, min=0, max=1000)
    """Action tokens that arrive before the first observed state wait (newest kept) and are answered once it
    arrives; 0 = drop them."""
    checkpoint: str = setting("")
    """World-model checkpoint (empty = the shipped default)."""
    horizon: int = setting(1, min=1, max=1000)
    """Rollout steps for a token with horizon 0."""
    max_horizon: int = setting(100, min=1, max=10_000)
    """Longest rollout [steps]; longer requests are capped."""
    frame_id: str = setting("odom")
    """Frame of the rollout when no points arrived yet."""
    backend: str = setting("torch", choices=("torch", "onnxruntime"))
    """Where the networks run: ``torch``, or ``onnxruntime`` (CPU) on graphs exported from this checkpoint."""
    onnx_dir: str = setting("")
    """backend onnxruntime: a ``genie4d export --model world-model`` folder of the checkpoint (empty = export it at
    start-up into the cache, ``$XDG_CACHE_HOME/genie4d/onnx``)."""
    device: str = setting("cpu", choices=("cpu", "cuda", "auto"))
    """backend torch: ``cpu``, ``cuda`` or ``auto`` (CUDA when available)."""


NODE_SCHEMAS: dict[str, type] = {"ingest": IngestSettings, "vigs_slam": VigsSlamSettings,
                                 "semantic4d": Semantic4DSettings, "world_model": WorldModelSettings}
"""Node name (the key of its section in config/*.yaml) -> settings dataclass. Nodes added later register here."""


def register_schema(node_name: str, schema: type) -> None:
    """Add a node's settings dataclass to :data:`NODE_SCHEMAS` (so presets validate its section)."""
    NODE_SCHEMAS[node_name] = schema
