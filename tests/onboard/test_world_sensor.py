"""`[sensors] fire = "world"` (issue 10 item 5): the drone's fire sensor takes its vehicle bridge's
`SensedPatch` over Zenoh (loopback peers): the latest one, empty when stale, forged or misshapen
patches refused and counted; the config section and its conflict with a camera."""

from __future__ import annotations

import time

import numpy as np
import pytest

from edge_agent.config import ConfigError, decode_agent_config
from edge_agent.world_sensor import WorldFireSensor
from shared import codec, keys
from shared.messages import SensedPatch, header
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def net():
    port = free_tcp_port()
    rx = ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"])).open()
    tx = ZenohTransport(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"])).open()
    yield rx, tx
    tx.close()
    rx.close()


def test_world_sensor_is_empty_when_stale_and_refuses_a_forged_or_misshapen_patch(net) -> None:
    class Manual:
        t = 100.0

        def now(self) -> float:
            return self.t

        def sleep(self, s: float) -> None:
            self.t += s

    clock = Manual()
    rx, tx = net
    sensor = WorldFireSensor(rx, "d1", clock, max_age_s=3.0)
    time.sleep(0.5)

    def patch_msg(sender: str, agent: str, step: int, patch: np.ndarray) -> bytes:
        return codec.encode(SensedPatch(**header(sender, step + 1, 0.0), agent_id=agent, world_id="w", step=step,
                                        time_s=float(step), pos_en_m=[100.0, 100.0], origin_en_m=[-65.0, -65.0],
                                        cell_m=30.0, patch=codec.pack_array(patch)))

    empty = sensor.sense(np.array([[100.0, 100.0]]))
    assert sensor.stale == 1 and not empty.patch.any()
    good = np.full((11, 11), 0.5, np.float32)
    tx.put(keys.sim_sensed("d1"), patch_msg("d1", "d1", 3, good), keys.QOS_SIM_STEP)
    tx.put(keys.sim_sensed("d1"), patch_msg("d2", "d1", 4, good), keys.QOS_SIM_STEP)  # another sender
    tx.put(keys.sim_sensed("d1"), patch_msg("d1", "d1", 5, np.full((5, 5), 0.5, np.float32)), keys.QOS_SIM_STEP)
    tx.put(keys.sim_sensed("d1"), patch_msg("d1", "d1", 6, np.full((11, 11), 7.0, np.float32)), keys.QOS_SIM_STEP)
    tx.put(keys.sim_sensed("d1"), patch_msg("d1", "d1", 2, good * 0), keys.QOS_SIM_STEP)  # older than the latest
    deadline = time.monotonic() + 5.0
    while sensor.drops.total < 4 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert sensor.drops.total == 4, sensor.drops.snapshot()
    got = sensor.sense(np.array([[100.0, 100.0]]))
    assert sensor.latest.step == 3 and sensor.used == 1
    np.testing.assert_array_equal(got.patch[0], good)
    np.testing.assert_array_equal(got.origin_en_m, [[-65.0, -65.0]])
    clock.t += 3.5  # the bridge went quiet: past max_age the drone senses nothing
    assert not sensor.sense(np.array([[100.0, 100.0]])).patch.any() and sensor.stale == 2


def test_sensors_fire_world_config() -> None:
    cfg = decode_agent_config({"sensors": {"fire": "world", "fire_max_age_s": 2.5}}, "agent.toml")
    assert cfg.sensors.fire == "world" and cfg.sensors.fire_max_age_s == 2.5
    assert decode_agent_config({}, "agent.toml").sensors.fire == "none"
    with pytest.raises(ConfigError, match="sensors.fire"):
        decode_agent_config({"sensors": {"fire": "camera"}}, "agent.toml")
    with pytest.raises(ConfigError, match="fire_max_age_s"):
        decode_agent_config({"sensors": {"fire": "world", "fire_max_age_s": 0}}, "agent.toml")
    with pytest.raises(ConfigError, match="two fire sensors"):
        decode_agent_config({"sensors": {"fire": "world"}, "camera": {"source": "files:/tmp/x"}}, "agent.toml")
