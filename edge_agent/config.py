"""The edge agent's configuration: typed, documented, defaults that run out of the box.

Decoded from TOML (`firefleet agent --config agent.toml`) into msgspec Structs that reject
unknown keys; the error names the key, e.g. "agent.toml: unknown key `vehicle.ulr`".
`deploy/rpi/agent.example.toml` is the commented example a test decodes. Sections: agent,
vehicle, zenoh, home, geofence, failsafe, radio, camera, sensors, security.
Frames: positions are ENU metres about the incident origin every drone and the station share;
altitudes are metres above the drone's home.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import msgspec

from edge_agent.env_sensors import BME280_ADDRESSES
from edge_agent.failsafe import Geofence
from edge_agent.hardware_id import AUTO_ID, SERIAL_SOURCES, auto_agent_id
from shared.errors import ConfigError, ContractError
from shared.groups import Group
from shared.ids import check_id
from shared.radio_codec import parse_signing_key, read_signing_key_file
from shared.units import REPORT_PERIOD_S

Backend = Literal["simulated", "mavsdk"]
StopAction = Literal["rtl", "land"]

LEGACY_EXAMPLE_ID = "drone-1"
"""The id the example config shipped with before `id = "auto"`: every drone installed from it
had this one, so a real vehicle refuses it."""
SIMULATED_DEFAULT_ID = "sim-1"
"""The id of a simulated bench agent whose config names none (a real vehicle must name one)."""


def _positive(v: float) -> bool:
    return math.isfinite(v) and v > 0


class AgentSection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    id: str = ""
    """Agent id, one Zenoh key chunk ([a-z0-9_-]{1,32}): firefleet/v1/agent/{id}/...; "auto":
    `rpi-<serial>` from the board's serial number. Required for a real vehicle; a simulated
    agent without one is `sim-1`."""
    group: str = "medium"
    """Capability group: small | medium | large (speed 4x/2x/1x, water 10/50/100 L)."""
    seed: int = 0
    """Seed of the policy's action sampling."""
    decision_period_s: float = 5.0
    """Seconds between policy decisions (each one commands a velocity and the pump)."""
    report_period_s: float = REPORT_PERIOD_S
    """Seconds between sensor reports to the station (the paper's 15 s)."""
    episode_s: float = 300.0
    """Seconds between trajectory uploads (the end of a learning episode)."""
    tick_s: float = 0.1
    """Loop period: inbound messages, telemetry and failsafe timing are checked this often."""
    policy_cache_dir: str = ""
    """Directory keeping verified policies across restarts; empty: memory only."""
    duration_s: float | None = None
    """Stop after this many seconds; unset: run until SIGINT/SIGTERM."""
    startup_wait_s: float = 300.0
    """At start, keep retrying (logged) for the serial device, the autopilot's heartbeat and
    the Zenoh router this long before exiting 1 (systemd then restarts the agent): a flight
    controller powered after the Pi, or a router not up yet, is waited for, not a failure."""

    def __post_init__(self) -> None:
        if self.id not in ("", AUTO_ID):  # resolved in decode_agent_config
            try:
                check_id(self.id, "agent id")
            except ContractError as e:
                raise ValueError(f"id must be one key chunk: {e}") from None
        try:
            Group.parse(self.group)
        except ValueError as e:
            raise ValueError(f"group must be small, medium or large: {e}") from None
        for name in ("decision_period_s", "report_period_s", "episode_s", "tick_s"):
            if not _positive(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number > 0")
        if not (math.isfinite(self.startup_wait_s) and self.startup_wait_s >= 0):
            raise ValueError("startup_wait_s must be a finite number >= 0")
        if self.duration_s is not None and not _positive(self.duration_s):
            raise ValueError("duration_s must be a finite number > 0 (leave it out to run until stopped)")


class VehicleSection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    backend: Backend = "simulated"
    """simulated (a kinematic point mass, nothing to connect) | mavsdk (ArduPilot over MAVLink)."""
    url: str = "serial:///dev/serial0:921600"
    """MAVSDK connection URL (mavsdk backend): serial:///dev/serial0:921600 on a Pi's GPIO UART,
    udpin://0.0.0.0:14550 for SITL or the emulator."""
    connect_timeout_s: float = 30.0
    """Wait this long for the autopilot, a GPS fix and a home position."""
    takeoff_alt_m: float = 20.0
    """Climb to this height above home before flying the policy (within the geofence band)."""
    wait_for_station: bool = True
    """mavsdk: stay on the ground until a ground station is present (its liveliness token)."""
    pump_servo: int = 9
    """Flight-controller servo output driving the pump (DO_SET_SERVO)."""
    pump_on_pwm: int = 1900
    pump_off_pwm: int = 1100
    call_timeout_s: float = 10.0
    """Timeout of one vehicle command (mode change, pump, setpoint)."""

    def __post_init__(self) -> None:
        if not self.takeoff_alt_m > 0:
            raise ValueError("takeoff_alt_m must be > 0")
        for name in ("connect_timeout_s", "call_timeout_s"):
            if not _positive(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number > 0")


class ZenohSection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    connect: list[str] = msgspec.field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Endpoints of the station or a Zenoh router, e.g. tcp/10.0.0.1:7447."""
    listen: list[str] = []
    """Endpoints this agent listens on (usually none: it connects)."""
    config_file: str = ""
    """A Zenoh JSON5 config (routers, TLS, user/password, ACL); the keys above go on top."""
    mode: Literal["peer", "client"] | None = None
    """peer: talk to the station directly; client: through a router (needed for its ACL to
    hold: a peer may reach other peers directly). Unset: config_file's mode, else peer."""
    lease_ms: int | None = None
    """Zenoh session lease: a vanished station is noticed after about this long (default 10 s)."""

    def __post_init__(self) -> None:
        if self.lease_ms is not None and self.lease_ms <= 0:
            raise ValueError("lease_ms must be > 0")


class HomeSection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    east_m: float | None = None
    """Home, refill and launch point, metres east of the incident origin. Required for a
    real vehicle; unset: 0 (the origin) for a simulated one."""
    north_m: float | None = None
    """Home, refill and launch point, metres north of the incident origin (as east_m)."""

    @property
    def is_set(self) -> bool:
        return self.east_m is not None and self.north_m is not None
    radius_m: float = 30.0
    """Within this distance of home a drone counts as home (refill; RTL lands)."""
    refill_time_s: float = 20.0
    """How long a refill at home takes."""

    def __post_init__(self) -> None:
        if not _positive(self.radius_m):
            raise ValueError("radius_m must be a finite number > 0")
        if not (math.isfinite(self.refill_time_s) and self.refill_time_s >= 0):
            raise ValueError("refill_time_s must be a finite number >= 0")


def _default_polygon() -> list[tuple[float, float]]:
    # A 6 km square around the incident origin: the station's default 4.8 km map plus a margin.
    return [(-600.0, -600.0), (5400.0, -600.0), (5400.0, 5400.0), (-600.0, 5400.0)]


class GeofenceSection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    enabled: bool = True
    """false: no fence (not for flight)."""
    polygon_en_m: list[tuple[float, float]] = msgspec.field(default_factory=_default_polygon)
    """Vertices [east_m, north_m] of a simple polygon, either orientation, not closed."""
    min_alt_m: float = 5.0
    """Lowest commanded altitude above home (takeoff and goto targets)."""
    max_alt_m: float = 120.0
    """Highest commanded altitude above home."""
    braking_accel_mps2: float = 2.5
    """Deceleration assumed for the stopping distance kept inside the fence (ArduCopter's
    WPNAV_ACCEL is 2.5 m/s^2); larger is less conservative."""
    latency_s: float = 0.5
    """Extra flight time allowed for inside the fence: telemetry age, command transport and
    a late decision step."""


class FailsafeSection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    link_hold_after_s: float = 0.0
    """No station this long: hover (HOLD)."""
    link_rtl_after_s: float = 60.0
    """No station this long: return home and land (RTL). Resumes when the station returns."""
    battery_margin_pct: float = 15.0
    """Battery reserve on top of the energy to fly home at the group speed."""
    battery_drain_pct_per_s: float = 0.05
    """Battery use while flying, percent per second (measure it for your airframe)."""
    battery_resume_pct: float = 90.0
    """A battery RTL ends only when the battery reads above this (a fresh pack)."""
    on_stop: StopAction = "rtl"
    """What the agent commands when it is stopped while flying (SIGTERM: `systemctl stop`,
    shutdown, a crash it can still handle): "rtl" flies home and lands, "land" lands where it
    is. Either way the vehicle is not left hovering in BRAKE with nobody commanding it."""

    def __post_init__(self) -> None:
        for name in ("link_hold_after_s", "link_rtl_after_s", "battery_margin_pct", "battery_drain_pct_per_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0")
        if self.link_rtl_after_s < self.link_hold_after_s:
            raise ValueError("link_rtl_after_s must be >= link_hold_after_s")


class RadioSection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    enabled: bool = False
    """Send compact reports through the flight controller's telemetry radio while no station
    is present on Zenoh (docs/radio-fallback.md)."""
    url: str = "udpout:127.0.0.1:14541"
    """pymavlink connection that reaches the flight controller (e.g. a mavlink-router UDP
    endpoint sharing the FC's UART with MAVSDK)."""
    source_system: int = 1
    """MAVLink system id of this drone (ArduPilot's SYSID_THISMAV)."""
    source_component: int = 191
    """MAVLink component id of the agent (191 = MAV_COMP_ID_ONBOARD_COMPUTER)."""
    signing_key: str = ""
    """MAVLink 2 signing secret shared with the station's radio bridge: 64 hex digits
    (`python -c 'import secrets; print(secrets.token_hex(32))'`). Empty (and no
    signing_key_file): frames go unsigned, and a bridge with a key refuses them."""
    signing_key_file: str = ""
    """A file holding the 64 hex digits instead (mode 0600); not together with signing_key."""
    signing_link_id: int = 1
    """MAVLink 2 signing link id of this radio link, 0..255."""

    def __post_init__(self) -> None:
        if self.signing_key and self.signing_key_file:
            raise ValueError("give signing_key or signing_key_file, not both")
        if self.signing_key:
            parse_signing_key(self.signing_key, "signing_key")
        if not 0 <= self.signing_link_id <= 255:
            raise ValueError("signing_link_id must be 0..255")

    def signing_secret(self) -> bytes | None:
        """The 32-byte key (read from signing_key_file when given), or None: unsigned."""
        if self.signing_key_file:
            try:
                return read_signing_key_file(self.signing_key_file)
            except (OSError, ValueError) as e:
                raise ConfigError(f"radio.signing_key_file: {e}") from e
        return parse_signing_key(self.signing_key) if self.signing_key else None


class CameraSection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    source: str = ""
    """Where frames come from; empty: no camera (the drone flies and reports without fire
    sensing). "picamera2" (or "picamera2:N"): the Pi's CSI camera through Picamera2 (the
    python3-picamera2 package; the venv made with --system-site-packages). A V4L2 device
    index ("0") or path ("/dev/video0", a USB camera), a GStreamer pipeline (anything with
    "!", ending in appsink; needs an OpenCV built with GStreamer, which the PyPI wheel is not)
    or a URL ("rtsp://...") for OpenCV; a directory of images; a video file; an .mcap
    recording (foxglove image channels)."""
    fov_deg: float = 70.0
    """Horizontal field of view of the (nadir, gimbal-held) camera."""
    width_px: int = 0
    """Capture width to request from a live camera; 0: the camera's default. The camera
    model always takes the frames' own size."""
    height_px: int = 0
    """Capture height to request from a live camera; 0: the camera's default."""
    yaw_deg: float = 0.0
    """Compass heading of the image's top edge (a gimbal that holds the camera north-up: 0)."""
    read_timeout_s: float = 0.5
    """Wait at most this long for a fresh frame from a live camera; none: no fire seen this step."""
    loop: bool = False
    """Image directory or video file: start again at the end (bench tests)."""
    detector_dir: str = ""
    """A local detector release directory (`firefleet ground train-detector --out`): its newest
    verified version is used and station releases are ignored. Empty: the detector comes from
    the ground station (fetched at start, then every announced newer release)."""
    detector_cache_dir: str = ""
    """Keeps verified detectors from the station across restarts; empty: memory only."""

    def __post_init__(self) -> None:
        if not 0.0 < self.fov_deg < 179.0:
            raise ValueError("fov_deg must be in (0, 179)")
        if self.width_px < 0 or self.height_px < 0:
            raise ValueError("width_px and height_px must be >= 0")
        if not self.read_timeout_s > 0:
            raise ValueError("read_timeout_s must be > 0")

    @property
    def enabled(self) -> bool:
        return bool(self.source.strip())


class Bme280Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: int = 1
    """I2C bus number: /dev/i2c-{bus} (1 on a Raspberry Pi's GPIO header, pins 3 and 5)."""
    address: int = 0x76
    """7-bit I2C address: 0x76 (SDO to GND, most breakouts) or 0x77 (SDO to VDDIO)."""

    def __post_init__(self) -> None:
        if self.bus < 0:
            raise ValueError("bus must be >= 0 (the N of /dev/i2c-N)")
        if self.address not in BME280_ADDRESSES:
            raise ValueError(f"address must be 0x76 or 0x77 (a BME280 answers only there), got {self.address:#x}")


class SensorsSection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The environment sensors in every report; none configured: temperature and humidity are
    reported unknown and the wind calm."""

    bme280: Bme280Section | None = None
    """Temperature, humidity and pressure from a Bosch BME280 on I2C, e.g.
    `bme280 = { bus = 1, address = 0x76 }`; unset: none."""
    wind: Literal["none", "ardupilot"] = "none"
    """"ardupilot": the flight controller's wind estimate (MAVLink WIND, mavsdk vehicle only)."""
    wind_max_age_s: float = 10.0
    """A WIND estimate older than this is unknown (reported calm)."""
    fire: Literal["none", "world"] = "none"
    """"world": the drone flies in a simulation world (issue 10 item 5) and senses the world's fire
    under it, published by its vehicle bridge (`SensedPatch`, `edge_agent.world_sensor`); its
    `[home]` must then be in the world's frame (the world's announced geodetic origin). Excludes
    `[camera]`."""
    fire_max_age_s: float = 3.0
    """A world patch older than this (agent clock) is not used: the drone senses nothing."""

    def __post_init__(self) -> None:
        if not _positive(self.wind_max_age_s):
            raise ValueError("wind_max_age_s must be a finite number > 0")
        if not _positive(self.fire_max_age_s):
            raise ValueError("fire_max_age_s must be a finite number > 0")

    @property
    def enabled(self) -> bool:
        return self.bme280 is not None or self.wind != "none"


class SecuritySection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    station_public_key: str | list[str] = ""
    """The ground station's Ed25519 public key: 64 hex characters, or the path of the
    `station.pub` that `firefleet ground keygen` (or the station's first start) wrote. A list
    trusts several (key rotation, docs/security.md). Policies, detectors, assignments,
    commands, announcements and the station status must be signed by one of them; empty:
    nothing from the network is accepted (the drone flies only on its failsafes)."""
    max_version_jump: int = 1000
    """A policy or detector more than this many versions past the installed one is refused."""

    def __post_init__(self) -> None:
        if self.max_version_jump < 1:
            raise ValueError("max_version_jump must be >= 1")
        from shared.signing import StationTrust

        try:
            StationTrust.parse(self.station_public_key)
        except ConfigError as e:
            raise ValueError(f"station_public_key must be 64 hex characters or a key file: {e}") from None

    def trust(self):
        """The `shared.signing.StationTrust` of this section."""
        from shared.signing import StationTrust

        return StationTrust.parse(self.station_public_key, self.max_version_jump)


class AgentConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Everything `firefleet agent` needs; every section and key is optional."""

    example: bool = False
    """True in deploy/rpi/agent.example.toml: the operator deletes it once the file describes
    this drone. A real vehicle refuses to fly while it is set (`flight_refusals`)."""
    agent: AgentSection = msgspec.field(default_factory=AgentSection)
    vehicle: VehicleSection = msgspec.field(default_factory=VehicleSection)
    zenoh: ZenohSection = msgspec.field(default_factory=ZenohSection)
    home: HomeSection = msgspec.field(default_factory=HomeSection)
    geofence: GeofenceSection = msgspec.field(default_factory=GeofenceSection)
    failsafe: FailsafeSection = msgspec.field(default_factory=FailsafeSection)
    radio: RadioSection = msgspec.field(default_factory=RadioSection)
    camera: CameraSection = msgspec.field(default_factory=CameraSection)
    sensors: SensorsSection = msgspec.field(default_factory=SensorsSection)
    security: SecuritySection = msgspec.field(default_factory=SecuritySection)

    @property
    def group(self) -> Group:
        return Group.parse(self.agent.group)

    @property
    def home_en_m(self) -> tuple[float, float]:
        return (self.home.east_m or 0.0, self.home.north_m or 0.0)


_UNKNOWN = re.compile(r"Object contains unknown field `(?P<key>[^`]+)`(?: - at `\$(?P<at>[^`]*)`)?")
_AT = re.compile(r"^(?P<msg>.*?) - at `\$(?P<at>[^`]*)`$")
_FIELD_FIRST = re.compile(r"^(?P<field>[a-z][a-z0-9_]*) (?P<rest>must .*)$")


def _dotted(at: str) -> str:
    return at.lstrip(".")


def _explain(e: msgspec.ValidationError, source: str) -> str:
    text = str(e)
    m = _UNKNOWN.match(text)
    if m:
        at = _dotted(m.group("at") or "")
        return f"{source}: unknown key `{at + '.' if at else ''}{m.group('key')}`"
    m = _AT.match(text)
    if m:
        at, msg = _dotted(m.group("at")), m.group("msg")
        f = _FIELD_FIRST.match(msg)  # "tick_s must be > 0" raised by a section's __post_init__
        if f:
            return f"{source}: `{at}.{f.group('field')}`: {msg}"
        return f"{source}: `{at}`: {msg}"
    return f"{source}: {text}"


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """`extra` on top of `base`, recursively; None values in `extra` leave `base` alone."""
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict):
            out[k] = _merge(out[k] if isinstance(out.get(k), dict) else {}, v)
        elif v is not None:
            out[k] = v
    return out


def _check(cfg: AgentConfig, source: str) -> None:
    """Rules across sections: what a Struct's own __post_init__ cannot see."""
    if cfg.sensors.fire == "world" and cfg.camera.enabled:
        raise ConfigError(f'{source}: `sensors.fire = "world"` and a `[camera]` are two fire sensors; keep one')
    if cfg.sensors.wind == "ardupilot" and cfg.vehicle.backend != "mavsdk":
        raise ConfigError(f'{source}: `sensors.wind = "ardupilot"` needs `vehicle.backend = "mavsdk"` '
                          "(the wind estimate comes from the flight controller)")
    g = cfg.geofence
    if not g.enabled:
        return
    try:
        fence = Geofence([list(p) for p in g.polygon_en_m], g.min_alt_m, g.max_alt_m, g.braking_accel_mps2, g.latency_s)
    except ValueError as e:
        raise ConfigError(f"{source}: `geofence`: {e}") from None
    if not fence.contains([cfg.home_en_m])[0]:
        e, n = cfg.home_en_m
        raise ConfigError(f"{source}: `home` ({e}, {n}) is outside the geofence polygon")
    if not g.min_alt_m <= cfg.vehicle.takeoff_alt_m <= g.max_alt_m:
        raise ConfigError(f"{source}: `vehicle.takeoff_alt_m` {cfg.vehicle.takeoff_alt_m} is outside the geofence "
                          f"altitudes [{g.min_alt_m}, {g.max_alt_m}]")
    if not math.isfinite(g.braking_accel_mps2) and cfg.vehicle.backend == "mavsdk":
        raise ConfigError(f"{source}: `geofence.braking_accel_mps2` must be finite for a real vehicle")


def _resolve_id(cfg: AgentConfig, source: str, serial_sources: Sequence[Path]) -> None:
    if cfg.agent.id == AUTO_ID:
        try:
            cfg.agent.id = auto_agent_id(serial_sources)
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from None
    elif not cfg.agent.id and cfg.vehicle.backend == "simulated":
        cfg.agent.id = SIMULATED_DEFAULT_ID
    # A real vehicle with no id stays "": flight_refusals says so with the other problems.


def decode_agent_config(raw: dict[str, Any], source: str = "(defaults)", *,
                        serial_sources: Sequence[Path] = SERIAL_SOURCES) -> AgentConfig:
    """A validated AgentConfig from a TOML-shaped dict; ConfigError names the bad key.

    `agent.id = "auto"` becomes `rpi-<serial>` read from `serial_sources`."""
    try:
        cfg = msgspec.convert(raw, AgentConfig)
    except msgspec.ValidationError as e:
        raise ConfigError(_explain(e, source)) from None
    _check(cfg, source)
    _resolve_id(cfg, source, serial_sources)
    return cfg


# The example's fence: a real drone flying it has had no fence drawn for its site.
EXAMPLE_POLYGON_EN_M: list[tuple[float, float]] = _default_polygon()


def flight_refusals(cfg: AgentConfig) -> list[str]:
    """Why this config must not fly a real vehicle (empty: it may). Only the mavsdk backend
    is checked: a simulated vehicle cannot hurt anyone.

    Catches a config still the example (its marker), one that names no drone or the id every
    old example install shared, no home, or the example's fence left in place."""
    if cfg.vehicle.backend != "mavsdk":
        return []
    out: list[str] = []
    if cfg.example:
        out.append("`example = true` is still set (delete it once this file describes this drone)")
    if not cfg.agent.id:
        out.append('`agent.id` is not set (a unique id, or "auto" for one from the board\'s serial number)')
    elif cfg.agent.id == LEGACY_EXAMPLE_ID:
        out.append(f'`agent.id` is the example\'s "{LEGACY_EXAMPLE_ID}" that every such install shares '
                   '(a unique id, or "auto")')
    if not cfg.home.is_set:
        out.append("`home.east_m`/`home.north_m` are not set (where this drone launches, about the incident origin)")
    if cfg.geofence.enabled and [tuple(map(float, p)) for p in cfg.geofence.polygon_en_m] == EXAMPLE_POLYGON_EN_M:
        out.append("`geofence.polygon_en_m` is the example's 6 km square (draw this site's fence)")
    return out


def load_agent_config(path: Path | str | None = None, overrides: dict[str, Any] | None = None, *,
                      serial_sources: Sequence[Path] = SERIAL_SOURCES) -> AgentConfig:
    """Read `path` (TOML; None: the embedded defaults), apply `overrides` (the same nested
    shape; None values ignored), validate. Raises ConfigError naming the file and key."""
    raw: dict[str, Any] = {}
    source = "(defaults)"
    if path is not None:
        path = Path(path)
        source = path.name
        try:
            raw = tomllib.loads(path.read_text())
        except OSError as e:
            raise ConfigError(f"cannot read agent config {path}: {e.strerror or e}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{source}: not valid TOML: {e}") from None
    if overrides:
        raw = _merge(raw, overrides)
    return decode_agent_config(raw, source, serial_sources=serial_sources)
