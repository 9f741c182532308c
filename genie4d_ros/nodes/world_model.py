"""``world_model`` node: latent actions and action-conditioned rollouts (genie4d_core.worldmodel.rollout).

Subscribes ``genie4d/points4d`` (PointCloud2 with at least ``x y z label``; when a ``t`` field is present only the
newest slice, ``t`` = its maximum, is the observed state; ``track_id`` is NOT passed on: the semantic-4D track ids
name pixels, not objects, so the world model groups dynamic-class points into objects itself) and ``genie4d/action_cmd``
(genie4d_msgs/ActionToken from a planner or a user). Publishes ``genie4d/latent_action`` (ActionToken, source
``inferred``, ``probabilities`` = the posterior over the codebook, one message per object and observed step) and
``genie4d/rollout`` (PointCloud2 in the points' frame, fields ``x y z t label`` with ``t`` = seconds AFTER the header
stamp, which is the last observation's stamp), and ``/diagnostics``.

Horizon: the token's ``horizon`` when > 0, else the ``horizon`` parameter (default 1 step), capped at ``max_horizon``.
A token whose action is outside the codebook, whose ``codebook_size`` differs from the model's, or whose probabilities
have the wrong length is dropped with a logged, counted warning. A token that arrives before any observed state waits
(``pending_tokens``, newest kept, older ones dropped and counted) and is answered once the first points arrive: late
rather than never. When the last observation holds no dynamic object the answer is an empty rollout (counted in
``rollouts_empty``). The delay from a token's arrival to its rollout is measured (``token_delay_ms_*`` on
/diagnostics), and so is how well the model forecasts what it then observes: ``one_step_improvement_vs_copy_last``
(1 − Σ latent error / Σ copy-last error over the latest ``one_step_checks``, at most 500; ``rollout.OneStepCheck``).
The process lowers its CPU priority at start-up (``nice``, default 5) so that the odometry keeps the
CPU; readiness and counters go to ``genie4d/node_state`` (:mod:`genie4d_ros.health`).
When ``genie4d_core.worldmodel.rollout`` is not installed the node still runs, reports it in /diagnostics (ERROR)
and drops every token (counted).
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from genie4d_msgs.msg import ActionToken
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2

from genie4d_core.config import WorldModelSettings
from genie4d_core.errors import Genie4DError
from genie4d_core.worldmodel.observation import observed_state
from genie4d_ros import conversions as conv
from genie4d_ros.health import HealthCounts, NodeHealth
from genie4d_ros.nodes._main import run_node
from genie4d_ros.nodes.semantic4d import lower_priority
from genie4d_ros.params import declare_settings


def rollout_cloud(steps: list[np.ndarray]) -> np.ndarray:
    """Per-step arrays (fields x y z t label, any dtypes) -> one (N,) array x y z t float32, label uint32."""
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<f4"), ("label", "<u4")])
    parts = []
    for s in steps:
        a = np.zeros(len(s), dt)
        for f in dt.names:
            a[f] = s[f]
        parts.append(a)
    return np.concatenate(parts) if parts else np.zeros(0, dt)


class WorldModelNode(Node):
    def __init__(self, **kwargs):
        super().__init__("world_model", **kwargs)
        cfg = self.settings = declare_settings(self, WorldModelSettings)
        self.niceness = lower_priority(cfg.nice, self.get_logger())
        self.horizon, self.max_horizon, self.frame_id = cfg.horizon, cfg.max_horizon, cfg.frame_id
        self.counts = {"points4d": 0, "observed": 0, "latent_actions": 0, "tokens": 0, "rollouts": 0,
                       "rollouts_empty": 0,
                       "tokens_dropped": 0, "bad_points4d": 0, "errors": 0}
        self.last_stamp = None
        self._lock = threading.Lock()
        self._waiting: deque = deque()  # (token, monotonic arrival) before the first observed state
        self.delays_ms: deque = deque(maxlen=1000)  # token arrival -> rollout published
        self.one_step: deque = deque(maxlen=500)  # (latent error, copy-last error) of the latest one-step checks
        self.health = NodeHealth(self, self._health)  # 'loading' now, before torch
        self.runner = None
        self.unavailable = ""
        try:
            from genie4d_core.worldmodel.rollout import WorldModelRunner
        except ImportError as exc:
            self.unavailable = f"world model not available (genie4d_core.worldmodel.rollout: {exc})"
            self.get_logger().error(self.unavailable)
        else:
            try:
                self.runner = WorldModelRunner.from_checkpoint(cfg.checkpoint or None, backend=cfg.backend,
                                                             onnx_dir=cfg.onnx_dir, device=cfg.device)
            except Genie4DError as exc:
                if cfg.checkpoint or (cfg.backend, cfg.onnx_dir, cfg.device) != ("torch", "", "cpu"):
                    raise  # a checkpoint or backend the user named: refuse the configuration (exit 2)
                self.unavailable = f"world model not available (no shipped checkpoint: {exc})"
                self.get_logger().error(self.unavailable)
        if self.runner is not None:
            self.get_logger().info(f"world model ready: backend {cfg.backend}, codebook {self.runner.codebook_size}, "
                                   f"step {self.runner.step_s:.3f} s")
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_latent = self.create_publisher(ActionToken, "genie4d/latent_action", reliable)
        self.pub_rollout = self.create_publisher(PointCloud2, "genie4d/rollout", QoSProfile(
            depth=5, reliability=ReliabilityPolicy.RELIABLE))
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(PointCloud2, "genie4d/points4d", self.on_points, QoSProfile(
            depth=5, reliability=ReliabilityPolicy.RELIABLE))
        self.create_subscription(ActionToken, "genie4d/action_cmd", self.on_action, reliable)
        self.create_timer(1.0, self.publish_diagnostics)
        self.health.ready()

    def _health(self) -> HealthCounts:
        c = self.counts
        return HealthCounts(c["points4d"] + c["tokens"], c["latent_actions"] + c["rollouts"],
                            c["tokens_dropped"] + c["bad_points4d"], len(self._waiting))

    def _drop(self, what: str, reason: str) -> None:
        with self._lock:
            self.counts["tokens_dropped" if what == "token" else "bad_points4d"] += 1
            n = self.counts["tokens_dropped" if what == "token" else "bad_points4d"]
        self.get_logger().warning(f"dropped {what}: {reason} ({n} so far)", throttle_duration_sec=2.0)

    def on_points(self, msg: PointCloud2) -> None:
        self.counts["points4d"] += 1
        if self.runner is None:
            return
        try:
            obs = observed_state(conv.cloud_to_structured(msg))
        except ValueError as exc:
            self._drop("points4d", str(exc))
            return
        if len(obs) == 0:
            self._drop("points4d", "no finite points")
            return
        try:
            with self._lock:
                actions = self.runner.observe(obs, conv.ns_from_time(msg.header.stamp) * 1e-9)
                self.last_stamp, self.frame_id = msg.header.stamp, msg.header.frame_id or self.frame_id
                self.counts["observed"] += 1
        except Genie4DError as exc:
            self._drop("points4d", str(exc))
            return
        while self._waiting:
            self._answer(*self._waiting.popleft())
        for a in actions:
            if a.one_step is not None:
                self.one_step.append((a.one_step.latent_error, a.one_step.copy_last_error))
            tok = ActionToken(action=int(a.action), codebook_size=int(self.runner.codebook_size),
                              probabilities=[float(x) for x in np.asarray(a.probabilities, float)],
                              source=ActionToken.SOURCE_INFERRED, horizon=0)
            tok.header = msg.header
            self.pub_latent.publish(tok)
            self.counts["latent_actions"] += 1

    def on_action(self, msg: ActionToken) -> None:
        self.counts["tokens"] += 1
        arrived = time.monotonic()
        if self.runner is None:
            self._drop("token", self.unavailable)
            return
        k = int(self.runner.codebook_size)
        if msg.codebook_size != k:
            self._drop("token", f"codebook_size {msg.codebook_size} != the model's {k}")
            return
        if not 0 <= msg.action < k:
            self._drop("token", f"action {msg.action} outside the codebook 0..{k - 1}")
            return
        if len(msg.probabilities) not in (0, k):
            self._drop("token", f"{len(msg.probabilities)} probabilities for a codebook of {k}")
            return
        if self.last_stamp is None:
            if self.settings.pending_tokens == 0:
                self._drop("token", "no observed state yet (no genie4d/points4d received)")
                return
            if len(self._waiting) >= self.settings.pending_tokens:
                self._waiting.popleft()
                self._drop("token", "older token replaced while waiting for the first genie4d/points4d")
            self._waiting.append((msg, arrived))
            return
        self._answer(msg, arrived)

    def _answer(self, msg: ActionToken, arrived: float) -> None:
        """Roll the model forward under a checked token and publish the rollout."""
        horizon = int(msg.horizon) if msg.horizon > 0 else self.horizon
        if horizon > self.max_horizon:
            self.get_logger().warning(f"horizon {horizon} capped at max_horizon {self.max_horizon}",
                                      throttle_duration_sec=5.0)
            horizon = self.max_horizon
        try:
            with self._lock:
                # no dynamic object in the last observation: the answer is an empty rollout (nothing to move)
                steps = self.runner.rollout(int(msg.action), horizon) if self.runner.objects else []
                stamp = self.last_stamp
                if not steps:
                    self.counts["rollouts_empty"] += 1
        except Genie4DError as exc:
            self._drop("token", str(exc))
            return
        cloud = rollout_cloud(steps)
        self.pub_rollout.publish(conv.structured_to_cloud(cloud, self.frame_id, conv.ns_from_time(stamp)))
        self.counts["rollouts"] += 1
        self.delays_ms.append((time.monotonic() - arrived) * 1e3)

    def publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name="genie4d/world_model", hardware_id="world_model")
        if self.runner is None:
            status.level, status.message = DiagnosticStatus.ERROR, self.unavailable
        elif self.counts["observed"] == 0:
            status.level, status.message = DiagnosticStatus.WARN, "waiting for genie4d/points4d"
        else:
            status.level, status.message = DiagnosticStatus.OK, "running"
        values = {**self.counts, "tokens_waiting": len(self._waiting)}
        if self.delays_ms:
            d = np.asarray(self.delays_ms)
            values.update(token_delay_ms_p50=round(float(np.median(d)), 1),
                          token_delay_ms_max=round(float(d.max()), 1))
        if self.one_step:
            e = np.asarray(self.one_step).sum(axis=0)
            values.update(one_step_checks=len(self.one_step),
                          one_step_improvement_vs_copy_last=round(float(1.0 - e[0] / max(e[1], 1e-12)), 3))
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)


def main(argv: list[str] | None = None) -> int:
    return run_node("world_model", WorldModelNode, argv)


if __name__ == "__main__":
    sys.exit(main())
