"""Identifiers that become one chunk of a Zenoh key expression."""

from __future__ import annotations

import re

from shared.errors import ContractError

_ID = re.compile(r"^[a-z0-9_-]{1,32}$")


def check_id(value: str, what: str = "id") -> str:
    """Return `value` if it is a valid key chunk, else raise ContractError naming `what`."""
    if not isinstance(value, str) or not _ID.match(value):
        raise ContractError(f"invalid {what} {value!r}: must match [a-z0-9_-]{{1,32}}")
    return value


def valid_id(value: str) -> bool:
    """`check_id` as a predicate (for loops over many ids)."""
    return isinstance(value, str) and _ID.match(value) is not None


def swarm_agent_id(prefix: str, index: int) -> str:
    return check_id(f"{prefix}-{index:05d}", "agent id")


def hosted_by(agent_id: str, host_id: str) -> bool:
    """Whether host `host_id` may speak for agent `agent_id`: the agent id starts with the host
    id (a drone is its own host; a swarm host's ids are `{prefix}-{index}`, `swarm_agent_id`).
    The same rule as the router's ACL, which lets a swarm host write only `agent/{prefix}$*`
    (`shared.zenoh_acl`), so a report cannot claim a host its key could not come from."""
    return bool(host_id) and agent_id.startswith(host_id)
