"""Ed25519 signatures by the ground station on what steers the fleet (issue 8 items 3, 4).

The station signs, with its private key, every policy and detector manifest it serves
(the manifest carries the blob's sha256 and size, so the signature covers the ONNX bytes)
and every control message it sends: assignments, operator commands, policy and detector
announcements, its status. Agents hold the station's public key(s) (`StationTrust`) and
refuse what is unsigned or does not verify.

What is signed is `signing_bytes(obj)`: a per-type context string (domain separation: a
signature on an assignment can never pass for one on a command), then the msgpack
encoding of the struct with its `signature` field empty. msgspec encodes a struct's
fields in declaration order and floats exactly, so the bytes are the same on every side
that has the same struct definition. Consequence for schema evolution: a field appended
to a signed struct (a minor bump) makes older agents drop it on decode and refuse the
signature -- they fail closed; update the agents before the station.

Keys on disk: the private key is PKCS#8 PEM (`station.key`, mode 0600); the public key is
one line of 64 hex characters (`station.pub`), which agent configs take as a path or
inline. Several public keys may be trusted at once (key rotation, docs/security.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from shared.errors import ConfigError
from shared.messages import (
    AgentCommand,
    Assignment,
    AssignmentBatch,
    DetectorAnnouncement,
    DetectorManifest,
    PolicyAnnouncement,
    PolicyManifest,
    StationStatus,
)

PRIVATE_KEY_FILE = "station.key"
PUBLIC_KEY_FILE = "station.pub"

CONTEXTS: dict[type, bytes] = {
    PolicyManifest: b"firefleet/v1/policy-manifest\0",
    DetectorManifest: b"firefleet/v1/detector-manifest\0",
    Assignment: b"firefleet/v1/assignment\0",
    AgentCommand: b"firefleet/v1/agent-command\0",
    PolicyAnnouncement: b"firefleet/v1/policy-announcement\0",
    DetectorAnnouncement: b"firefleet/v1/detector-announcement\0",
    StationStatus: b"firefleet/v1/station-status\0",
    AssignmentBatch: b"firefleet/v1/assignment-batch\0",
}
"""Every type the station signs, with its context string."""

# Stable reason codes of a refusal (drop counters and the stores' `refused` key on them).
NO_KEY = "no_key"
"""This agent holds no station public key: it trusts nothing from the network."""
UNSIGNED = "unsigned"
BAD_SIGNATURE = "bad_signature"
"""Tampered, or signed by a key this agent does not trust: the two cannot be told apart."""
REPLAYED = "replayed"
"""An older (or same-numbered, different) version than installed, an older round, a
command sequence number already seen."""
IMPLAUSIBLE_VERSION = "implausible_version"
"""More than `max_version_jump` versions past the installed one."""


class SignatureRejected(Exception):
    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


def _encoder() -> msgspec.msgpack.Encoder:
    return msgspec.msgpack.Encoder()


_ENC = _encoder()


def signing_bytes(obj: msgspec.Struct) -> bytes:
    """The bytes a signature covers: context, then the struct with an empty signature."""
    ctx = CONTEXTS.get(type(obj))
    if ctx is None:
        raise TypeError(f"{type(obj).__name__} is not a signed type")
    return ctx + _ENC.encode(msgspec.structs.replace(obj, signature=""))


class StationSigner:
    """The station's private key."""

    def __init__(self, key: Ed25519PrivateKey) -> None:
        self._key = key
        self.public_key = key.public_key()
        self.public_hex = public_key_hex(self.public_key)

    @classmethod
    def generate(cls) -> "StationSigner":
        return cls(Ed25519PrivateKey.generate())

    @classmethod
    def from_file(cls, path: str | Path) -> "StationSigner":
        """Read a PKCS#8 PEM private key; ConfigError (naming the file) if it is not one."""
        path = Path(path)
        try:
            key = serialization.load_pem_private_key(path.read_bytes(), password=None)
        except OSError as e:
            raise ConfigError(f"cannot read the station signing key {path}: {e.strerror or e}") from None
        except (ValueError, TypeError) as e:
            raise ConfigError(f"{path} is not an unencrypted PEM private key: {e}") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise ConfigError(f"{path} is not an Ed25519 private key")
        return cls(key)

    def write(self, out_dir: str | Path) -> tuple[Path, Path]:
        """Write `station.key` (mode 0600, never overwritten) and `station.pub` into `out_dir`."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        priv, pub = out / PRIVATE_KEY_FILE, out / PUBLIC_KEY_FILE
        pem = self._key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                      serialization.NoEncryption())
        fd = os.open(priv, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # raises if it exists
        with os.fdopen(fd, "wb") as f:
            f.write(pem)
        os.chmod(priv, 0o600)
        pub.write_text(self.public_hex + "\n")
        return priv, pub

    def signature(self, obj: msgspec.Struct) -> str:
        return self._key.sign(signing_bytes(obj)).hex()

    def sign(self, obj):
        """`obj` with its `signature` field set."""
        return msgspec.structs.replace(obj, signature=self.signature(obj))


def load_or_create_signer(key_dir: str | Path) -> StationSigner:
    """The key in `key_dir/station.key`, created (with `station.pub`) if there is none."""
    path = Path(key_dir) / PRIVATE_KEY_FILE
    if path.exists():
        return StationSigner.from_file(path)
    signer = StationSigner.generate()
    signer.write(key_dir)
    return signer


def public_key_hex(key: Ed25519PublicKey) -> str:
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw).hex()


def _is_hex_key(s: str) -> bool:
    return len(s) == 64 and all(c in "0123456789abcdefABCDEF" for c in s)


def load_public_key(spec: str) -> Ed25519PublicKey:
    """A public key from 64 hex characters, or from a file holding them (or a PEM public key).
    ConfigError if it is neither."""
    s = spec.strip()
    if _is_hex_key(s):
        return Ed25519PublicKey.from_public_bytes(bytes.fromhex(s))
    path = Path(s).expanduser()
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"station public key {spec!r}: neither 64 hex characters nor a readable file "
                          f"({e.strerror or e})") from None
    text = data.decode("ascii", "replace").strip()
    if _is_hex_key(text):
        return Ed25519PublicKey.from_public_bytes(bytes.fromhex(text))
    try:
        key = serialization.load_pem_public_key(data)
    except ValueError:
        raise ConfigError(f"station public key file {path}: not 64 hex characters or a PEM public key") from None
    if not isinstance(key, Ed25519PublicKey):
        raise ConfigError(f"station public key file {path}: not an Ed25519 key")
    return key


@dataclass
class StationTrust:
    """The station public keys an agent accepts, and how far a version may jump."""

    keys: list[Ed25519PublicKey] = field(default_factory=list)
    max_version_jump: int = 1000
    """A policy or detector more than this many versions past the installed one is refused
    (with nothing installed any version is accepted)."""

    @classmethod
    def parse(cls, specs: str | list[str], max_version_jump: int = 1000) -> "StationTrust":
        items = [specs] if isinstance(specs, str) else list(specs)
        return cls([load_public_key(s) for s in items if s.strip()], max_version_jump)

    @property
    def enabled(self) -> bool:
        return bool(self.keys)

    def verify(self, obj) -> None:
        """Raise SignatureRejected(no_key | unsigned | bad_signature) unless a trusted key signed `obj`."""
        if not self.keys:
            raise SignatureRejected(NO_KEY, "no station public key configured")
        sig_hex = obj.signature
        if not sig_hex:
            raise SignatureRejected(UNSIGNED, type(obj).__name__)
        try:
            sig = bytes.fromhex(sig_hex)
        except ValueError:
            raise SignatureRejected(BAD_SIGNATURE, "not hex") from None
        data = signing_bytes(obj)
        for k in self.keys:
            try:
                k.verify(sig, data)
                return
            except InvalidSignature:
                continue
        raise SignatureRejected(BAD_SIGNATURE, type(obj).__name__)

    def check_version(self, new: int, installed: int) -> None:
        """Raise SignatureRejected(replayed | implausible_version) unless `new` may follow `installed`."""
        if new <= installed:
            raise SignatureRejected(REPLAYED, f"v{new} after v{installed}")
        if installed > 0 and new > installed + self.max_version_jump:
            raise SignatureRejected(IMPLAUSIBLE_VERSION, f"v{new} after v{installed} (max jump {self.max_version_jump})")


NO_TRUST = StationTrust()
"""Trusts nothing: every network artifact and control message is refused (`no_key`)."""
