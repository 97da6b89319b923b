"""What a Firefleet recording holds, written once for the recorder and the replay.

Raw channels: one per concrete Zenoh key, topic `/zenoh/<key>`, message encoding "msgpack"
(the exact bytes that crossed Zenoh, `shared.codec`), the key in the channel's metadata
under "key". Foxglove schemas lose information (a LocationFix has no water level), so the
replay reads only these.
"""

from __future__ import annotations

import re
from pathlib import Path

RAW_PREFIX = "/zenoh/"
RAW_ENCODING = "msgpack"
RAW_SCHEMA_NAME = "firefleet.Message"
RAW_SCHEMA_ENCODING = "firefleet-msgspec"
RAW_SCHEMA_TEXT = (b"msgpack of shared.messages.Message (msgspec tagged union, tag field 'kind'); "
                   b"decode with shared.codec.decode")
KEY_METADATA = "key"
TRAJECTORY_TEMPLATE = "{episode}/{part}"
"""A trajectory upload's key ends in episode/part: one channel per agent (not one per upload)
whose metadata key ends in this template; the replay fills it from the payload."""

TOPIC_LOG = "/station/log"
TOPIC_FIRE_GRID = "/fire/grid"
TOPIC_FIRE_MAP = "/fire/geojson"
TOPIC_PLAN = "/plan/scene"
TOPIC_DRONES = "/drones/scene"
FRAME = "enu"
"""The one 3D frame: ENU metres about the incident origin."""


def fix_topic(agent_id: str) -> str:
    return f"/drones/{agent_id}/fix"


def raw_topic(key: str) -> str:
    return RAW_PREFIX + key


def segment_path(path: Path, index: int) -> Path:
    """Segment `index` of a recording: 0 is `path` itself, then STEM.1.mcap, STEM.2.mcap, ..."""
    return path if index == 0 else path.with_name(f"{path.stem}.{index}{path.suffix}")


def existing_segments(path: Path) -> dict[int, Path]:
    """index -> file of the segments of `path` on disk."""
    out = {0: path} if path.is_file() else {}
    pattern = re.compile(re.escape(path.stem) + r"\.(\d+)" + re.escape(path.suffix) + "$")
    if path.parent.is_dir():
        for p in path.parent.iterdir():
            m = pattern.match(p.name)
            if m and p.is_file():
                out[int(m.group(1))] = p
    return out
