"""The project's error hierarchy: typed errors with a default message (Skybrush style)."""

from __future__ import annotations


class FirefleetError(Exception):
    """Root of every error Firefleet raises on purpose."""

    default_message = "firefleet error"

    def __init__(self, message: str | None = None) -> None:
        super().__init__(message or self.default_message)


class ContractError(FirefleetError):
    """A value breaks a contract in `shared` (bad id, bad layout, bad unit)."""

    default_message = "contract violated"


class ConfigError(FirefleetError):
    """A configuration file or option is invalid; the message names the key."""

    default_message = "invalid configuration"


class IncompatibleVersion(ContractError):
    """A peer speaks a schema or layout version this side cannot read."""

    default_message = "incompatible version"


class BadMessage(ContractError):
    """A received payload was rejected; `reason` is a stable code that drop counters use."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class PolicyRejected(FirefleetError):
    """A policy blob failed its hash, signature, version or layout checks and was not installed.

    `reason` is a stable code: sha256, layout, onnx_load, or one of `shared.signing`'s
    (no_key, unsigned, bad_signature, replayed, implausible_version)."""

    default_message = "policy rejected"

    def __init__(self, message: str | None = None, reason: str = "rejected") -> None:
        self.reason = reason
        super().__init__(message)


class TransportError(FirefleetError):
    """A Zenoh session cannot be opened: an endpoint in use, malformed or not resolvable, a bad
    Zenoh config file. The message is one line naming the endpoints."""

    default_message = "cannot open the Zenoh session"


class VehicleError(FirefleetError):
    """A vehicle backend call failed; subclasses say how (timeout, rejected, not connected)."""

    default_message = "vehicle error"


class TransportUnreachable(TransportError):
    """A client-mode session found none of its connect endpoints listening (a router not up
    yet): worth retrying, unlike a malformed endpoint or one already in use."""
