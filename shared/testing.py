"""Example messages (one per kind) and helpers that tests and conformance checks share."""

from __future__ import annotations

import msgspec
import numpy as np

from shared.activities import Activity, ActivityType
from shared.codec import decode, encode, pack_array
from shared.groups import Group
from shared.messages import (
    MESSAGE_TYPES,
    AgentCommand,
    AgentStatus,
    Assignment,
    AssignmentBatch,
    HostJoin,
    MergedDrops,
    SensedPatch,
    WaterDrops,
    WorldAnnouncement,
    WorldScenario,
    CommandKind,
    Detection,
    DetectorAnnouncement,
    DetectorBlob,
    DetectorManifest,
    FirePatch,
    PolicyAnnouncement,
    PolicyBlob,
    PolicyManifest,
    ReportBatch,
    SensorReport,
    StationStatus,
    StatusBatch,
    TrajectoryBatch,
    header,
)
from shared.observation import OBS_DIM


def example_manifest() -> PolicyManifest:
    return PolicyManifest(group=Group.MEDIUM, activity_type=ActivityType.FIGHT_HOTSPOT, version=3, parent_version=2,
                          algorithm="ppo", sha256="0" * 64, size_bytes=1234, obs_layout_version=1,
                          action_layout_version=1, obs_dim=OBS_DIM, n_actions=18, input_name="obs",
                          output_name="logits", created_s=12.5, trained_on_episode=1)


def example_detector_manifest() -> DetectorManifest:
    return DetectorManifest(version=2, sha256="0" * 64, size_bytes=70_512, input_name="image",
                            output_names=["fire_prob", "intensity"], input_size_px=(384, 384), input_layout="NHWC",
                            input_dtype="uint8", color_order="RGB", output_stride=4, threshold=0.5,
                            pixel_scale=1.0 / 255.0, mean_rgb=[0.45, 0.45, 0.40], std_rgb=[0.25, 0.25, 0.25],
                            created_s=1_700_000_000.0, kind="detector", precision="fp32", architecture="firesegnet")


def example_activity() -> Activity:
    return Activity(id="h-40-41", type=ActivityType.FIGHT_HOTSPOT, target_east_m=1215.0, target_north_m=1245.0,
                    radius_m=45.0, complexity=3.2, min_group=Group.MEDIUM, required_agents=2,
                    points_en_m=[1200.0, 1230.0, 1230.0, 1260.0])


def example_messages() -> dict[str, object]:
    """One valid message of every kind, keyed by its tag."""
    patch = np.arange(121, dtype=np.uint8).reshape(11, 11)
    out = {
        "report": SensorReport(**header("sw1-00001", 7, 105.0), agent_id="sw1-00001", group=Group.SMALL,
                               east_m=100.0, north_m=-20.0, up_m=30.0, vel_east_mps=1.0, vel_north_mps=-2.0,
                               battery_pct=88.0, water_l=7.5, state="executing", activity_id="e-1-3",
                               activity_type=ActivityType.FIGHT_EDGE, policy_version=2, wind_speed_mps=3.0,
                               wind_from_deg=225.0, temperature_c=31.0, humidity_pct=18.0,
                               fire=FirePatch(origin_east_m=-65.0, origin_north_m=-185.0, cell_m=30.0,
                                              intensity=pack_array(patch)),
                               detections=[Detection(east_m=110.0, north_m=-10.0, area_m2=900.0, intensity=0.8)]),
        "assignment": Assignment(**header("gs1", 3, 105.2), agent_id="sw1-00001", round_s=105.0,
                                 activities=[example_activity()]),
        "trajectory": TrajectoryBatch(**header("sw1-00001", 9, 300.0), agent_id="sw1-00001", group=Group.SMALL,
                                      activity_type=ActivityType.FIGHT_EDGE, policy_version=2, episode=0, part=0,
                                      final=True, obs=pack_array(np.zeros((3, OBS_DIM), np.float32)),
                                      actions=pack_array(np.array([1, 10], np.int64)),
                                      logp=pack_array(np.array([-2.5, -2.9], np.float32)),
                                      rewards=pack_array(np.array([0.0, 50.0], np.float32)), terminated=False),
        "policy_announcement": PolicyAnnouncement(**header("gs1", 4, 310.0), manifest=example_manifest()),
        "policy_blob": PolicyBlob(**header("gs1", 5, 311.0), manifest=example_manifest(), onnx=b"\x08\x07"),
        "agent_status": AgentStatus(**header("sw1-00001", 10, 0.0), agent_id="sw1-00001", group=Group.SMALL,
                                    state="idle", policy_versions={"small/edge": 2}, event="start"),
        "agent_command": AgentCommand(**header("gs1", 7, 330.0), agent_id="sw1-00001", command=CommandKind.RTL,
                                      reason="operator: smoke over the ridge"),
        "station_status": StationStatus(**header("gs1", 6, 320.0), station_id="gs1", round_s=315.0, known_agents=60,
                                        episodes_trained=[0], policy_versions={"small/edge": 2},
                                        drops={"report/undecodable": 1}, assignments_sent=600,
                                        assignment_violations=0, agents_on_latest_policy=55),
        "detector_announcement": DetectorAnnouncement(**header("gs1", 8, 340.0), manifest=example_detector_manifest()),
        "detector_blob": DetectorBlob(**header("gs1", 9, 341.0), manifest=example_detector_manifest(),
                                      onnx=b"\x08\x08"),
    }
    hosted = msgspec.structs.replace(out["report"], host_id="sw1")
    out["report_batch"] = ReportBatch(**header("sw1", 11, 105.0), host_id="sw1",
                                      reports=[hosted, msgspec.structs.replace(hosted, sender="sw1-00002",
                                                                               agent_id="sw1-00002", fire=None)])
    out["status_batch"] = StatusBatch(**header("sw1", 12, 0.0), host_id="sw1",
                                      statuses=[msgspec.structs.replace(out["agent_status"], host_id="sw1")])
    out["assignment_batch"] = AssignmentBatch(**header("gs1", 13, 105.2), host_id="sw1",
                                              assignments=[out["assignment"],
                                                           msgspec.structs.replace(out["assignment"], agent_id="sw1-00002",
                                                                                   activities=[])])
    scenario = WorldScenario(seed=1, grid_cells=200, cell_m=30.0, fire_units=1.0, hotspots=10, wind_speed_mps=3.0,
                             wind_to_deg=45.0, base_moisture=0.08, staging_ring_m=250.0, fire_model="grid")
    out["world_announcement"] = WorldAnnouncement(**header("world", 1, 0.0), world_id="5eed", scenario=scenario,
                                                  fire_dt_s=1.0, steps=300, iterations=1, episode_s=300.0,
                                                  digest_every=15, hosts=["ha", "hb"], started=True)
    out["host_join"] = HostJoin(**header("ha", 1, 0.0), host_id="ha", agents=150)
    drops_xy = pack_array(np.array([[3000.0, 2990.0], [3010.5, 3100.0]]))
    drops_l = pack_array(np.array([2.5, 20.0]))
    out["water_drops"] = WaterDrops(**header("ha", 2, 15.0), host_id="ha", world_id="5eed", step=15,
                                    agent_index=pack_array(np.array([3, 7], np.int32)), pos_en_m=drops_xy,
                                    litres=drops_l, digest="00ff")
    out["merged_drops"] = MergedDrops(**header("world", 2, 15.0), world_id="5eed", step=15, hosts=["ha", "hb"],
                                      counts=[2, 0], pos_en_m=drops_xy, litres=drops_l, digest="00ff")
    patch = np.zeros((11, 11), np.float32)
    patch[5, 5] = 0.75
    out["sensed_patch"] = SensedPatch(**header("d1", 3, 16.0), agent_id="d1", world_id="5eed", step=15, time_s=16.0,
                                      pos_en_m=[3000.0, 2990.0], origin_en_m=[2820.0, 2820.0], cell_m=30.0,
                                      patch=pack_array(patch))
    assert {type(m) for m in out.values()} == set(MESSAGE_TYPES), "every message kind needs an example"
    return out


def assert_roundtrip(msg: object) -> None:
    back = decode(encode(msg))  # type: ignore[arg-type]
    assert back == msg, f"{type(msg).__name__} did not survive encode/decode"
