"""What every stereo_dic node shares: guarded inputs, routed outputs, diagnostics, a worker.

A node declares its inputs with ``add_input(topic, type, callback, qos)`` and its outputs with
``add_output(topic, type, qos)``. Live, these are ordinary rclpy subscriptions and publishers;
camera inputs (``adaptive=True``) take the reliability their publishers offer (see
``stereo_dic.ros.qos``) and are made again when a publisher appears that they cannot match.
The offline driver (``stereo_dic.nodes.offline``) attaches the same node objects to a local bus:
it reads ``node.inputs`` to deliver messages straight to the callbacks and sets ``node.bus``, so
``emit`` hands outputs to the bus instead of DDS, and ``node.worker`` runs its jobs at once. The
callbacks are the same code either way.

Every input callback is guarded: a message that cannot be used (a ``StereoDicError``: bad
encoding, missing field, wrong size) is counted, logged (throttled) and reported in the
diagnostics, and the node keeps running. Any other exception is a fault of the node: it is
logged with its traceback, counted as ``internal_errors`` and turns the node's status to ERROR.
"""
from __future__ import annotations

import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from rclpy.qos_overriding_options import QoSOverridingOptions

from stereo_dic.errors import StereoDicError
from stereo_dic.nodes import diagnostics
from stereo_dic.nodes.parameters import ParamSpec, declare, values
from stereo_dic.nodes.worker import Worker
from stereo_dic.ros import qos

NAMESPACE = "/stereo"
DIAGNOSTICS_TOPIC = "/diagnostics"
LOG_THROTTLE_S = 5.0

IMAGE_QOS = qos.image_qos()
CAMERA_INFO_QOS = qos.camera_info_qos()
RESULT_QOS = qos.results_qos()
LATCHED_QOS = qos.latched_qos()
TILES_QOS = qos.tiles_qos()


@dataclass
class Input:
    topic: str  # fully qualified
    msg_type: type
    callback: Callable[[Any], None]  # guarded
    latched: bool = False  # transient local: takes the last message published before it


class DicNode(Node):
    """Base class: parameters from a spec table, guarded inputs, routed outputs, health."""

    def __init__(self, name: str, specs: list[ParamSpec], *, namespace: str = NAMESPACE,
                 **node_kwargs) -> None:
        super().__init__(name, namespace=namespace, **node_kwargs)
        self.specs = specs
        declare(self, specs)
        self.params = values(self, specs)
        self._params_changed = False
        self.add_post_set_parameters_callback(self._on_params_set)
        self.inputs: list[Input] = []
        self.outputs: dict[str, Any] = {}
        self.bus = None  # set by the offline driver
        self.health = diagnostics.NodeHealth(
            f"{self.get_namespace().rstrip('/')}/{self.get_name()}")
        self.worker = Worker(self)
        self._inputs_by_topic: dict[str, Any] = {}
        self._input_args: dict[str, tuple] = {}  # topic -> what add_input subscribed it with
        self._reported: set[str] = set()
        self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, RESULT_QOS)
        self._diag_timer = self.create_timer(1.0, self.guard(self.publish_health, "diagnostics"))

    def warm_up(self, settings, *, given_points: bool = False, scattered: bool = False) -> None:
        """Compile (or load from cache) the tracking kernels ``settings`` use, before the node
        subscribes: compiling holds the GIL, and during a stream it would stall the executor
        until images are lost (``core.tracking.warmup``)."""
        from stereo_dic.core.tracking.warmup import warm_up
        seconds = warm_up(settings, given_points=given_points, scattered=scattered)
        if seconds > 2.0:
            self.get_logger().info(f"compiled the tracking kernels in {seconds:.0f} s (the "
                                   "first start after an install; cached from now on)")

    def destroy_node(self) -> None:
        self.worker.close()
        super().destroy_node()

    # ---------------------------------------------------------------- parameters
    def _on_params_set(self, params) -> None:
        for p in params:
            self.params[p.name] = p.value
        self._params_changed = True

    def take_param_change(self) -> bool:
        """True once after a run-time parameter change (the node rebuilds what depends on it)."""
        changed, self._params_changed = self._params_changed, False
        return changed

    # ---------------------------------------------------------------- topics
    def fq(self, topic: str) -> str:
        return self.resolve_topic_name(topic)

    def add_input(self, topic: str, msg_type: type, callback: Callable[[Any], None],
                  profile: QoSProfile, *, adaptive: bool = False, raw: bool = False) -> None:
        """Subscribe ``topic``; ``adaptive``: a camera topic whose publishers may offer either
        reliability (the subscription is made again when one it cannot match appears);
        ``raw``: the callback gets the CDR bytes (the recorder; never on the offline bus)."""
        guarded = self.guard(callback, topic)
        if not raw:
            self.inputs.append(Input(self.fq(topic), msg_type, guarded, _latched(profile)))
        self._input_args[topic] = (msg_type, guarded, profile, adaptive, raw)
        self._subscribe(topic, msg_type, guarded, profile, adaptive, raw)

    def set_subscribed(self, topic: str, subscribed: bool) -> bool:
        """Live: make or destroy the subscription of input ``topic`` (an input needed only at
        times, so that its messages do not travel when they are not needed); offline the bus
        keeps delivering and the callback decides. True when something changed."""
        if self.bus is not None or (topic in self._inputs_by_topic) == subscribed:
            return False
        if subscribed:
            self._subscribe(topic, *self._input_args[topic])
        else:
            self.destroy_subscription(self._inputs_by_topic.pop(topic))
        return True

    def _subscribe(self, topic, msg_type, callback, profile, adaptive, raw=False) -> None:
        events = None
        if adaptive:
            events = SubscriptionEventCallbacks(
                incompatible_qos=lambda info: self._resubscribe(topic, msg_type, callback,
                                                                profile, raw))
        self._inputs_by_topic[topic] = self.create_subscription(
            msg_type, topic, callback, profile, event_callbacks=events, raw=raw,
            qos_overriding_options=QoSOverridingOptions.with_default_policies())

    def _resubscribe(self, topic, msg_type, callback, profile, raw=False) -> None:
        """A publisher appeared whose QoS the subscription cannot match (a best-effort camera
        met a subscription made while only reliable ones, or none, were known): make it again
        from a timer (not inside its own event), now resolved against every publisher."""
        def again():
            timer.cancel()
            self.destroy_timer(timer)
            old = self._inputs_by_topic.pop(topic, None)
            if old is not None:
                self.destroy_subscription(old)
            self._subscribe(topic, msg_type, callback, profile, True, raw)
            self.get_logger().info(f"{topic}: subscription made again to match its "
                                   "publishers' reliability")
        timer = self.create_timer(0.05, again)

    def add_output(self, topic: str, msg_type: type, qos: QoSProfile) -> None:
        self.outputs[topic] = self.create_publisher(
            msg_type, topic, qos,
            qos_overriding_options=QoSOverridingOptions.with_default_policies())

    def emit(self, topic: str, msg: Any) -> None:
        if self.bus is not None:
            self.bus.publish(self.fq(topic), msg, self,
                             latched=_latched(self.outputs[topic].qos_profile))
        else:
            self.outputs[topic].publish(msg)

    def guard(self, callback: Callable[..., None], what: str) -> Callable[..., None]:
        """Wrap a callback (of a subscription, timer or guard condition): a bad message is
        counted and reported, a fault logged in full."""
        def guarded(*args: Any) -> None:
            try:
                callback(*args)
            except Exception as exc:  # noqa: BLE001 - sorted by job_failed, never lost
                self.job_failed(what, exc)
        guarded.__name__ = getattr(callback, "__name__", "callback")
        return guarded

    def job_failed(self, what: str, exc: Exception) -> None:
        """A callback or a worker job raised: expected input errors are rejected messages;
        anything else is an internal error, logged once per place with its traceback."""
        if isinstance(exc, StereoDicError):
            self.reject(f"{what}: {exc}")
            return
        reason = f"{what}: {type(exc).__name__}: {exc}"
        self.health.internal_error(reason)
        where = "".join(traceback.format_exception(exc))
        site = f"{what}:{type(exc).__name__}:{traceback.extract_tb(exc.__traceback__)[-1:]}"
        if site not in self._reported:
            self._reported.add(site)
            self.get_logger().error(f"internal error in {reason}\n{where}")
        else:
            self.get_logger().error(f"internal error again in {reason}",
                                    throttle_duration_sec=LOG_THROTTLE_S)

    def reject(self, reason: str) -> None:
        self.health.rejected(reason)
        self.get_logger().warning(f"message rejected: {reason}",
                                  throttle_duration_sec=LOG_THROTTLE_S)

    def notice(self, text: str) -> None:
        """Something the node did by itself (a recovery): a WARN in the log and diagnostics."""
        self.health.notice(text)
        self.get_logger().warning(text)

    # ---------------------------------------------------------------- diagnostics
    def standing_statuses(self) -> list:
        """Statuses sent with every health message (e.g. which reference is in use)."""
        return []

    def publish_health(self, extra: list | None = None, stamp=None) -> None:
        if stamp is None:
            stamp = self.get_clock().now().to_msg()
        msg = diagnostics.array(stamp, [self.health.to_status(), *self.standing_statuses(),
                                        *(extra or [])])
        if self.bus is not None:
            self.bus.publish(DIAGNOSTICS_TOPIC, msg, self)
        else:
            self._diag_pub.publish(msg)


def _latched(profile: QoSProfile) -> bool:
    return profile.durability == DurabilityPolicy.TRANSIENT_LOCAL


def now_s() -> float:
    return time.perf_counter()


def stamp_age_s(node: Node, stamp) -> float:
    """Wall-clock age of a header stamp (the live latency); NaN when clocks are unrelated."""
    now = node.get_clock().now().nanoseconds
    age = (now - (int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec))) / 1e9
    return age if 0 <= age < 60 else float("nan")


def valid_fraction(valid: np.ndarray) -> float:
    return float(np.mean(valid)) if valid.size else 0.0


def latency_s(node: Node, stamp, processing_s: float) -> float:
    """Age of the pair's stamp when its result goes out (live cameras), else the node's own
    processing time (a bag's stamps are not wall-clock time)."""
    age = stamp_age_s(node, stamp)
    return age if age == age else processing_s
