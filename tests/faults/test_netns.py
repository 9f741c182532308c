"""The graph split across hosts: network namespaces made by the test (``ip netns``, veth pairs on a bridge in its
own namespace), nodes talking over DDS on UDP only (``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``: no shared memory, no
loopback shortcut), discovery by multicast on the subnet (``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``).

Fast: a DDS ping across two namespaces, with the bytes counted on the listener's veth. Slow: ingest in one
namespace, vigs_slam in another, every other node of ``config/graph.yaml`` and the recorder in a third; the
recording matches the single-host run of the same graph. Skipped with the reason where namespaces cannot be made;
the namespaces are always deleted (fixture finalizer, registered before the first one is created).
"""
from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from genie4d_ros.launcher import Launcher, NodeSpec, load_graph, resolve_params_file

pytestmark = pytest.mark.ros

IP = shutil.which("ip") or "/usr/sbin/ip"
BAG = Path(__file__).resolve().parents[2] / "bags" / "euroc_synth_10s.mcap"
_ids = itertools.count()
# slower than real time: the VIO keeps up even on a loaded 2-core machine, so both runs process every image and
# their outputs can be compared (at 1x under load it drops images, differently in each run)
RATE = 0.25


def _ip(*args: str) -> str:
    return subprocess.run([IP, *args], check=True, capture_output=True, text=True, timeout=30).stdout


class NetnsLab:
    """Namespaces ``<prefix>_<role>`` with one veth each, bridged in ``<prefix>_br`` on 10.231.<k>.0/24."""

    def __init__(self, prefix: str, subnet: int):
        self.prefix, self.subnet = prefix, subnet
        self.created: list[str] = []
        self.roles: dict[str, str] = {}  # role -> namespace
        self.address: dict[str, str] = {}

    def create(self, roles: list[str]) -> None:
        br = f"{self.prefix}_br"
        _ip("netns", "add", br)
        self.created.append(br)
        _ip("-n", br, "link", "add", "br0", "type", "bridge")
        _ip("-n", br, "link", "set", "br0", "up")
        for i, role in enumerate(roles):
            ns = f"{self.prefix}_{role}"
            _ip("netns", "add", ns)
            self.created.append(ns)
            _ip("link", "add", "v0", "netns", ns, "type", "veth", "peer", "name", f"p{i}", "netns", br)
            _ip("-n", br, "link", "set", f"p{i}", "master", "br0")
            _ip("-n", br, "link", "set", f"p{i}", "up")
            addr = f"10.231.{self.subnet}.{i + 1}"
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "v0")
            _ip("-n", ns, "link", "set", "v0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "route", "add", "default", "dev", "v0")  # multicast discovery leaves on the veth
            self.roles[role], self.address[role] = ns, addr

    def prefix_cmd(self, role: str) -> list[str]:
        return [IP, "netns", "exec", self.roles[role]]

    def rx_bytes(self, role: str) -> int:
        out = subprocess.run([*self.prefix_cmd(role), "cat", "/sys/class/net/v0/statistics/rx_bytes"],
                             check=True, capture_output=True, text=True, timeout=10).stdout
        return int(out.strip())

    def cleanup(self) -> None:
        for ns in reversed(self.created):  # deleting a namespace removes its veth ends and the bridge
            subprocess.run([IP, "netns", "del", ns], capture_output=True, timeout=30)
        self.created.clear()


@pytest.fixture
def netns_lab(request):
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (CAP_SYS_ADMIN); this run is not root")
    if not Path(IP).exists():
        pytest.skip("iproute2 'ip' not found (Debian package iproute2)")
    k = next(_ids)
    lab = NetnsLab(f"g4d{os.getpid() % 100000}{k}", subnet=(os.getpid() + k) % 250)
    request.addfinalizer(lab.cleanup)  # before anything exists: a half-made lab is removed too
    return lab


def make_lab(lab: NetnsLab, roles: list[str]) -> NetnsLab:
    try:
        lab.create(roles)
    except (subprocess.CalledProcessError, OSError) as exc:
        detail = getattr(exc, "stderr", "") or str(exc)
        pytest.skip(f"cannot create network namespaces / veth pairs here: {detail.strip()}")
    return lab


def udp_env(ros_env: dict) -> dict:
    """DDS over UDPv4 only (no shared-memory transport), discovery on the subnet (multicast over the veths)."""
    return {**ros_env, "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}


PING = """
import sys, time, rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("genie4d_netns_" + sys.argv[1])
got = []
t0 = time.monotonic()
if sys.argv[1] == "talker":
    pub = node.create_publisher(String, "genie4d_netns_ping", 10)
    while time.monotonic() - t0 < 30:
        pub.publish(String(data="x" * 1000))
        rclpy.spin_once(node, timeout_sec=0.05)
else:
    node.create_subscription(String, "genie4d_netns_ping", got.append, 10)
    while time.monotonic() - t0 < 30 and len(got) < 20:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(f"received {len(got)} in {time.monotonic() - t0:.2f} s")
"""


def test_dds_ping_across_namespaces_over_udp(netns_lab, ros_env) -> None:
    lab = make_lab(netns_lab, ["a", "b"])
    env = udp_env(ros_env)
    rx0 = lab.rx_bytes("b")
    talker = subprocess.Popen([*lab.prefix_cmd("a"), sys.executable, "-c", PING, "talker"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        listener = subprocess.run([*lab.prefix_cmd("b"), sys.executable, "-c", PING, "listener"], env=env,
                                  capture_output=True, text=True, timeout=60)
    finally:
        talker.kill()
        talker.wait(10)
    assert "received 20" in listener.stdout, listener.stdout + listener.stderr
    assert lab.rx_bytes("b") - rx0 > 20 * 1000, "the messages crossed the veth (UDP), not a shortcut"


class NetnsLauncher(Launcher):
    """The pip-path launcher with each node run inside its namespace (``ip netns exec`` execs: same pid)."""

    def __init__(self, lab: NetnsLab, role_of: dict[str, str], *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.lab, self.role_of = lab, role_of

    def command(self, spec: NodeSpec) -> list[str]:
        return [*self.lab.prefix_cmd(self.role_of[spec.name]), *super().command(spec)]


def graph_run(out: Path, env: dict, lab: NetnsLab | None = None, rate: float = RATE) -> dict:
    """Every node of config/graph.yaml plus the recorder; ingest replays the bag once at ``rate``."""
    graph = load_graph()
    recorder = NodeSpec("recorder", "genie4d_ros.nodes.recorder", "recorder", max_restarts=0)
    specs = [recorder, *graph]
    # the recorder and the VIO listen to both the IMU and the images (other nodes may take only images)
    listeners = 1 + any(s.name == "vigs_slam" for s in graph)
    overrides = {"recorder": [f"output:={out / 'recording.mcap'}"],
                 "ingest": [f"path:={BAG}", f"rate:={rate}", f"wait_for_subscribers:={listeners}",
                            "wait_timeout_s:=60.0"]}
    args = (specs, resolve_params_file("euroc"), overrides)
    if lab is None:
        launcher = Launcher(*args, env=env, log_dir=out / "logs")
    else:
        role_of = {s.name: {"ingest": "ingest", "vigs_slam": "vio"}.get(s.name, "other") for s in specs}
        launcher = NetnsLauncher(lab, role_of, *args, env=env, log_dir=out / "logs")
    t0 = time.monotonic()
    launcher.run(timeout_s=60.0 + 12.0 / rate, poll_s=0.1)
    assert any("ingest exited cleanly" in e for e in launcher.events), launcher.events
    assert not any("crashed" in e for e in launcher.events), launcher.events
    assert not launcher.escalations, launcher.events
    return {"wall_s": time.monotonic() - t0, **read_outputs(out / "recording.mcap")}


def read_outputs(path: Path) -> dict:
    from mcap.reader import make_reader

    from genie4d_core.io import open_source

    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for _, channel, _ in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    with open_source(path, require_calibration=False, ground_truth_topic="/genie4d/odometry") as src:
        odom = {p.t_ns: np.asarray(p.p_parent_m, float) for p in src.ground_truth()}
    return {"counts": counts, "odometry": odom}


def compare(single: dict, split: dict) -> dict:
    """Figures of the split run against the single-host run (odometry matched by stamp)."""
    common = sorted(set(single["odometry"]) & set(split["odometry"]))
    diff = np.array([np.linalg.norm(single["odometry"][t] - split["odometry"][t]) for t in common])
    agree = next((i for i, d in enumerate(diff) if d > 0.01), len(diff))  # poses equal to 1 cm from the start
    return {"counts_single": single["counts"], "counts_split": split["counts"], "odometry_common": len(common),
            "odometry_single": len(single["odometry"]), "odometry_split": len(split["odometry"]),
            "poses_equal_to_1cm_from_start": agree,
            "position_diff_median_m": float(np.median(diff)) if len(diff) else None,
            "position_diff_max_m": float(diff.max()) if len(diff) else None}


@pytest.mark.slow
def test_graph_split_across_namespaces_matches_single_host(netns_lab, ros_env, tmp_path) -> None:
    """The VIO under CPU contention is not bit-reproducible: on this 2-core machine under load 10+, two single-host
    runs differed from each other as much as from a split run (keyframes 26-27, odometry 184-185 poses; positions
    equal for the first 10-91 poses, median difference 0.6-3.6 cm, and once a 9.6 m maximum when one run lost
    tracking). So the inputs are compared exactly, the outputs within those run-to-run margins."""
    lab = make_lab(netns_lab, ["ingest", "vio", "other"])
    single = graph_run(tmp_path / "single", ros_env)
    rx0 = lab.rx_bytes("vio")
    split = graph_run(tmp_path / "split", udp_env(ros_env), lab)
    c = compare(single, split)
    print(c)
    # the VIO's inputs (201 images of 376x240 mono8 and 2 001 IMU samples) crossed its veth
    assert lab.rx_bytes("vio") - rx0 > 180 * 376 * 240, c
    for topic in ("/imu/data_raw", "/camera/image_raw"):  # the recorder (third namespace) got every input
        assert c["counts_split"].get(topic) == c["counts_single"].get(topic) > 0, (topic, c)
    kf_single, kf_split = (x["counts"].get("/genie4d/keyframe", 0) for x in (single, split))
    assert kf_single > 10 and abs(kf_split - kf_single) <= max(2, round(0.1 * kf_single)), c
    assert abs(c["odometry_split"] - c["odometry_single"]) <= 0.05 * c["odometry_single"], c
    assert c["odometry_common"] > 100 and c["position_diff_median_m"] < 0.1, c
