"""Firefleet's messages as Foxglove well-known schemas (pure functions, no I/O).

Every 3D message is in one frame, `format.FRAME` ("enu": metres east, north, up about the
incident origin), so Foxglove's 3D panel needs no transforms; the Map panel gets geodetic
positions through `shared.geo` about the recording's configured origin.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    GeoJson,
    Grid,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    LocationFix,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

from ground_station.recording.format import FRAME
from shared.activities import Activity, ActivityType
from shared.geo import GeoOrigin, enu_to_global
from shared.groups import Group
from shared.messages import SensorReport

_GROUP_COLOUR = {Group.SMALL: Color(r=0.2, g=0.8, b=1.0, a=1.0), Group.MEDIUM: Color(r=1.0, g=0.9, b=0.2, a=1.0),
                 Group.LARGE: Color(r=0.9, g=0.3, b=1.0, a=1.0)}
_ACTIVITY_COLOUR = {ActivityType.FIGHT_EDGE: Color(r=1.0, g=0.55, b=0.0, a=0.6),
                    ActivityType.FIGHT_HOTSPOT: Color(r=1.0, g=0.1, b=0.1, a=0.6)}
_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def timestamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(east: float, north: float, up: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=float(east), y=float(north), z=float(up)), orientation=_IDENTITY)


def location_fix(rep: SensorReport, origin: GeoOrigin, ns: int) -> LocationFix:
    """A drone's report as a map position; what the map cannot show goes in `metadata`."""
    lat, lon, alt = enu_to_global(rep.east_m, rep.north_m, rep.up_m, origin)
    meta = {"agent_id": rep.agent_id, "group": rep.group.key if hasattr(rep.group, "key") else str(rep.group),
            "state": rep.state, "battery_pct": f"{rep.battery_pct:.1f}", "water_l": f"{rep.water_l:.1f}",
            "activity": rep.activity_id or "", "policy_version": str(rep.policy_version), "sent_s": f"{rep.sent_s:.3f}"}
    return LocationFix(timestamp=timestamp(ns), frame_id=rep.agent_id, latitude=lat, longitude=lon, altitude=alt,
                       velocity=Vector3(x=rep.vel_east_mps, y=rep.vel_north_mps, z=0.0),
                       color=_GROUP_COLOUR.get(rep.group), metadata=[KeyValuePair(key=k, value=v) for k, v in meta.items()])


def fire_grid(intensity_u8: np.ndarray, origin_east_m: float, origin_north_m: float, cell_m: float, ns: int) -> Grid:
    """The fused fire map (uint8, 0..255; row 0 at the south edge, rows north, columns east:
    the FireMap convention, which is also Grid's y-major order)."""
    a = np.ascontiguousarray(intensity_u8, dtype=np.uint8)
    rows, cols = a.shape
    return Grid(timestamp=timestamp(ns), frame_id=FRAME, pose=_pose(origin_east_m, origin_north_m),
                column_count=cols, cell_size=Vector2(x=cell_m, y=cell_m), row_stride=cols, cell_stride=1,
                fields=[PackedElementField(name="intensity", offset=0, type=PackedElementFieldNumericType.Uint8)],
                data=a.tobytes())


def fire_geojson(intensity_u8: np.ndarray, origin_east_m: float, origin_north_m: float, cell_m: float,
                 origin: GeoOrigin, threshold: float, max_polygons: int) -> tuple[GeoJson, int]:
    """Burning cells (>= threshold) as map polygons, the strongest `max_polygons`; returns the
    message and how many burning cells were left out."""
    a = np.asarray(intensity_u8)
    level = int(np.ceil(threshold * 255))
    rows, cols = np.nonzero(a >= level)
    values = a[rows, cols]
    order = np.argsort(-values, kind="stable")[:max_polygons]
    features = []
    for i in order:
        r, c = int(rows[i]), int(cols[i])
        e0, n0 = origin_east_m + c * cell_m, origin_north_m + r * cell_m
        ring = []
        for de, dn in ((0, 0), (cell_m, 0), (cell_m, cell_m), (0, cell_m), (0, 0)):
            lat, lon, _ = enu_to_global(e0 + de, n0 + dn, 0.0, origin)
            ring.append([round(lon, 7), round(lat, 7)])
        v = int(values[i]) / 255.0
        features.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]},
                         "properties": {"intensity": round(v, 3),
                                        "style": {"color": "#ff3000", "weight": 0, "fillColor": "#ff3000",
                                                  "fillOpacity": round(0.2 + 0.6 * v, 2)}}})
    doc = {"type": "FeatureCollection", "features": features}
    return GeoJson(geojson=json.dumps(doc, separators=(",", ":"))), int(len(rows) - len(order))


def _clear(ns: int) -> list[SceneEntityDeletion]:
    """Each scene message replaces the previous one whole."""
    return [SceneEntityDeletion(timestamp=timestamp(ns), type=SceneEntityDeletionType.All, id="")]


def plan_scene(activities: Sequence[Activity], assignment: Mapping[str, Sequence[Activity]],
               positions: Mapping[str, tuple[float, float, float]], ns: int) -> SceneUpdate:
    """One round's activities (a disc at the target, the geometry's cells, a label) and an
    assignment line from every assigned drone whose position is known to its first activity."""
    ts = timestamp(ns)
    entities = []
    for act in activities:
        colour = _ACTIVITY_COLOUR.get(act.type, Color(r=1, g=1, b=1, a=0.5))
        pts = act.points_en_m
        cubes = [CubePrimitive(pose=_pose(pts[i], pts[i + 1], 0.5), size=Vector3(x=8.0, y=8.0, z=1.0), color=colour)
                 for i in range(0, len(pts) - 1, 2)]
        r = max(float(act.radius_m), 5.0)
        entities.append(SceneEntity(
            timestamp=ts, frame_id=FRAME, id=f"activity/{act.id}",
            metadata=[KeyValuePair(key="type", value=act.type.key), KeyValuePair(key="complexity", value=f"{act.complexity:.2f}"),
                      KeyValuePair(key="min_group", value=act.min_group.key),
                      KeyValuePair(key="required_agents", value=str(act.required_agents))],
            cylinders=[CylinderPrimitive(pose=_pose(act.target_east_m, act.target_north_m, 0.25),
                                         size=Vector3(x=2 * r, y=2 * r, z=0.5), bottom_scale=1.0, top_scale=1.0, color=colour)],
            cubes=cubes,
            texts=[TextPrimitive(pose=_pose(act.target_east_m, act.target_north_m, 15.0), billboard=True, font_size=14.0,
                                 scale_invariant=True, color=Color(r=1, g=1, b=1, a=1),
                                 text=f"{act.id} r={act.required_agents}")]))
    line_pts: list[Point3] = []
    for aid, acts in sorted(assignment.items()):
        if not acts or aid not in positions:
            continue
        e, n, u = positions[aid]
        line_pts += [Point3(x=e, y=n, z=u), Point3(x=acts[0].target_east_m, y=acts[0].target_north_m, z=0.5)]
    if line_pts:
        entities.append(SceneEntity(timestamp=ts, frame_id=FRAME, id="assignments",
                                    lines=[LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_pose(0, 0), thickness=1.5,
                                                         scale_invariant=True, points=line_pts,
                                                         color=Color(r=1, g=1, b=1, a=0.5))]))
    return SceneUpdate(deletions=_clear(ns), entities=entities)


def drone_scene(tracks: Mapping[str, Iterable[tuple[float, float, float]]], groups: Mapping[str, Group], ns: int) -> SceneUpdate:
    """Every drone as a sphere at its newest position with its recent track as a line."""
    ts = timestamp(ns)
    entities = []
    for aid, track in sorted(tracks.items()):
        pts = list(track)
        if not pts:
            continue
        colour = _GROUP_COLOUR.get(groups.get(aid, Group.SMALL), Color(r=1, g=1, b=1, a=1))
        e, n, u = pts[-1]
        lines = []
        if len(pts) >= 2:
            lines = [LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(0, 0), thickness=1.0, scale_invariant=True,
                                   points=[Point3(x=p[0], y=p[1], z=p[2]) for p in pts], color=colour)]
        entities.append(SceneEntity(timestamp=ts, frame_id=FRAME, id=f"drone/{aid}",
                                    spheres=[SpherePrimitive(pose=_pose(e, n, u), size=Vector3(x=12.0, y=12.0, z=12.0), color=colour)],
                                    lines=lines))
    return SceneUpdate(deletions=_clear(ns), entities=entities)


def log_level(levelno: int) -> LogLevel:
    if levelno >= logging.CRITICAL:
        return LogLevel.Fatal
    if levelno >= logging.ERROR:
        return LogLevel.Error
    if levelno >= logging.WARNING:
        return LogLevel.Warning
    if levelno >= logging.INFO:
        return LogLevel.Info
    return LogLevel.Debug


def log_message(levelno: int, name: str, text: str, ns: int, file: str = "", line: int = 0) -> Log:
    return Log(timestamp=timestamp(ns), level=log_level(levelno), message=text, name=name, file=file, line=line)
