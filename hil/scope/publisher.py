"""Flight-log rows to the scope's channels, for any Foxglove sink (a live WebSocket
server, an MCAP file): one ``Context`` holds the channels, the sinks attach to it.

``publish(log, upto)`` sends every whole window of rows below ``upto`` that it has not
sent: the topics at their decimated rate (min/max envelopes), the full-rate topics one
message per tick, the 3-D scene at its own rate. It is called from a host thread,
never from the tick: the rows below the loop's write count are final, and reading
them costs the loop nothing.
"""

from __future__ import annotations

import json
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import FrameTransformChannel, SceneUpdateChannel

from hil.core.config import ConfigError, RigConfig
from hil.runtime import flightlog as FL
from hil.scope import scene
from hil.scope.signals import BY_TOPIC, SIGNALS, TOPICS, every_ticks, schema, windows

SCENE_TOPIC, TF_TOPIC = "/scene", "/tf"


def full_rate_topics(text: str) -> tuple[str, ...]:
    """``scope.full_rate``: comma-separated topics sent every tick; each must exist."""
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    for name in names:
        if name not in BY_TOPIC:
            raise ConfigError("scope.full_rate", f"no topic {name!r:.60}; the topics are "
                              f"{', '.join(TOPICS)}")
    return names


class ScopePublisher:
    """The scope's channels in one context, and what of the log each has sent."""

    def __init__(self, cfg: RigConfig, waypoints: np.ndarray, context: foxglove.Context,
                 t0_ns: int = 0, rate_hz: float | None = None) -> None:
        sc = cfg["scope"]
        self.dt = float(cfg["sim"]["dt_s"])
        full = set(full_rate_topics(sc["full_rate"]))
        rate = float(sc["rate_hz"] if rate_hz is None else rate_hz)
        self.every = {s.topic: 1 if s.topic in full else every_ticks(rate, self.dt)
                      for s in SIGNALS}
        self.scene_every = every_ticks(float(sc["scene_rate_hz"]), self.dt)
        self.t0_ns = int(t0_ns)
        self.channels = {s.topic: foxglove.Channel(s.topic, schema=schema(s),
                                                   message_encoding="json", context=context)
                         for s in SIGNALS}
        self.scene_ch = SceneUpdateChannel(SCENE_TOPIC, context=context)
        self.tf_ch = FrameTransformChannel(TF_TOPIC, context=context)
        self.sent = dict.fromkeys(TOPICS, 0)  # next unsent tick, per topic
        self.per_topic = dict.fromkeys((*TOPICS, SCENE_TOPIC, TF_TOPIC), 0)
        self.scene_sent = 0
        self._arena_sent = False
        self._buf: np.ndarray | None = None  # push's rows not yet sent by every topic
        self._base = 0
        self.messages = 0
        sf = cfg["safety"]
        self._arena = (np.asarray(sf["volume_min_m"]), np.asarray(sf["volume_max_m"]),
                       np.asarray(waypoints, float).reshape(-1, 3))

    def restart(self, t0_ns: int) -> None:
        """A new flight (the daemon's next file): its ticks count from 0 again."""
        self.t0_ns = int(t0_ns)
        self.sent = dict.fromkeys(TOPICS, 0)
        self.scene_sent = 0
        self._arena_sent = False
        self._buf, self._base = None, 0

    def log_time(self, t_s: float) -> int:
        return self.t0_ns + int(round(t_s * 1e9))

    def publish(self, log: np.ndarray, upto: int) -> int:
        """Send the whole windows below row ``upto`` of a whole flight's ``log``; the
        messages sent."""
        return self._publish(log, upto, 0)

    def push(self, rows: np.ndarray, k_first: int) -> int:
        """The streaming form (the daemon's recorder hands over what it wrote): ``rows``
        are ticks ``k_first...``, each chunk following the last; only the rows a window
        still needs are kept. The messages sent."""
        if self._buf is None:
            self._buf, self._base = np.array(rows, np.float64), int(k_first)
        elif k_first != self._base + len(self._buf):
            raise ValueError(f"rows from tick {k_first} do not follow tick "
                             f"{self._base + len(self._buf) - 1}")
        else:
            self._buf = np.concatenate([self._buf, rows])
        n = self._publish(self._buf, self._base + len(self._buf), self._base)
        keep = min(min(self.sent.values()), self.scene_sent)
        if keep > self._base:
            self._buf = self._buf[keep - self._base:]
            self._base = keep
        return n

    def _publish(self, log: np.ndarray, upto: int, base: int) -> int:
        n0 = self.messages
        for topic, ch in self.channels.items():
            every, k0 = self.every[topic], self.sent[topic]
            k1 = k0 + (upto - k0) // every * every
            if k1 <= k0:
                continue
            for msg in windows(BY_TOPIC[topic], log, k0, k1, every, base):
                ch.log(json.dumps(msg, allow_nan=False), log_time=self.log_time(msg["t"]))
                self.messages += 1
                self.per_topic[topic] += 1
            self.sent[topic] = k1
        self._scene(log, upto, base)
        return self.messages - n0

    def _scene(self, log: np.ndarray, upto: int, base: int) -> None:
        if not self._arena_sent and upto > 0:
            self._arena_sent = True
            self.scene_ch.log(scene.arena(self.log_time(0.0), *self._arena),
                              log_time=self.log_time(0.0))
            self.messages += 1
            self.per_topic[SCENE_TOPIC] += 1
        k = self.scene_sent + self.scene_every - 1
        while k < upto:
            row = log[k - base]
            t_ns = self.log_time(float(row[FL.L_T]))
            update, tf = scene.robot(t_ns, row)
            self.scene_ch.log(update, log_time=t_ns)
            self.tf_ch.log(tf, log_time=t_ns)
            self.messages += 2
            self.per_topic[SCENE_TOPIC] += 1
            self.per_topic[TF_TOPIC] += 1
            k += self.scene_every
        self.scene_sent = k - self.scene_every + 1

    def counts(self) -> dict[str, Any]:
        return {"messages": self.messages, "per_topic": dict(self.per_topic)}
