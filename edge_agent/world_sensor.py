"""`[sensors] fire = "world"`: a drone flying in a simulated world (issue 10 item 5) senses the
world's fire, not a camera's.

The drone (real, SITL, or the MAVLink emulator) is flown unchanged; beside it a vehicle bridge
(`sim.vehicle_bridge`) holds a lockstep replica of the world's fire, puts the drone's water on it,
and publishes after every fire step the patch of the replica under the drone (`SensedPatch` on
`keys.sim_sensed(agent_id)`). This sensor returns the latest one: the edge agent may not import
the simulator (tests/architecture), so the patch crosses Zenoh. A patch older than `max_age_s`
on the agent's clock (the bridge or the world went away, or the drone outran the lockstep) is
not used: the sensor returns an empty patch, counts it (`stale`) and logs the first.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from shared import codec, keys
from shared.clock import Clock
from shared.errors import BadMessage
from shared.messages import SensedPatch
from shared.observation import SENSOR_CELLS
from shared.transport import ZenohTransport

from edge_agent.sensors import NullFireSensor, SensedFire

log = logging.getLogger(__name__)


def decode_sensed_patch(agent_id: str, payload: bytes) -> SensedPatch:
    """A bridge's patch as this drone takes it: ingress checks (bounds: `codec.check_bounds`), the
    sender and `agent_id` this drone, the patch `SENSOR_CELLS` square (the observation's layout)."""
    msg = codec.decode_ingress(payload, SensedPatch, sender_in_key=agent_id)
    if msg.agent_id != agent_id:
        raise BadMessage(codec.SENDER_MISMATCH, f"patch of {msg.agent_id!r} on the key of {agent_id!r}")
    if tuple(msg.patch.shape) != (SENSOR_CELLS, SENSOR_CELLS):
        raise BadMessage(codec.BAD_ARRAY, f"patch {tuple(msg.patch.shape)}, the observation needs {SENSOR_CELLS}^2")
    return msg


class WorldFireSensor:
    """The latest `SensedPatch` of this one drone (a `FireSensor` for one agent)."""

    def __init__(self, transport: ZenohTransport, agent_id: str, clock: Clock, max_age_s: float = 3.0,
                 cell_m: float = 30.0) -> None:
        self.agent_id = agent_id
        self.clock = clock
        self.max_age_s = max_age_s
        self.drops = codec.DropCounter()
        self.stale = 0
        """Senses answered with an empty patch (none yet, or the latest older than `max_age_s`)."""
        self.used = 0
        self._empty = NullFireSensor(cell_m=cell_m)
        self._lock = threading.Lock()
        self._latest: tuple[float, SensedPatch, np.ndarray] | None = None
        transport.subscribe(keys.sim_sensed(agent_id), self._on_patch)

    def _on_patch(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sensed_patch(self.agent_id, payload)
            patch = codec.unpack_array(msg.patch, "float32", ndim=2)
        except BadMessage as e:
            self.drops.drop("sensed_patch", e.reason, e.detail)
            return
        with self._lock:
            if self._latest is not None and msg.step < self._latest[1].step:
                self.drops.drop("sensed_patch", codec.STALE, f"step {msg.step} after {self._latest[1].step}")
                return
            self._latest = (self.clock.now(), msg, patch)

    @property
    def latest(self) -> SensedPatch | None:
        with self._lock:
            return self._latest[1] if self._latest is not None else None

    def sense(self, pos_en_m: np.ndarray) -> SensedFire:
        pos_en_m = np.asarray(pos_en_m, np.float64).reshape(-1, 2)
        with self._lock:
            latest = self._latest
        if len(pos_en_m) != 1 or latest is None or self.clock.now() - latest[0] > self.max_age_s:
            if self.stale == 0:
                log.warning("agent %s: no fresh fire patch from the world's bridge (max age %.1f s): sensing nothing",
                            self.agent_id, self.max_age_s)
            self.stale += 1
            return self._empty.sense(pos_en_m)
        _, msg, patch = latest
        self.used += 1
        return SensedFire(patch[None].copy(), np.array([msg.origin_en_m], np.float64), float(msg.cell_m))
