"""Who may do what on a robot's keys over the network: the rights of each remote role (the
common name of its certificate), defined once. The robot's router applies them
(whleaper/net/security.py) and docs/protocol.md's rights table is generated from them."""

from __future__ import annotations

from dataclasses import dataclass

#: The remote roles: a station's certificate has one of these as its common name.
ROLES = ("operator", "observer")


@dataclass(frozen=True)
class Right:
    """What a role may do on some keys (relative to ``whleaper/<robot id>/``)."""

    action: str  # "put", "subscribe", "query" or "liveliness"
    keys: tuple[str, ...]
    doc: str


#: The rights of each remote role, defined once: the router's access control and docs/protocol.md.
#: ``estop`` is the emergency stop: any authenticated role may put it, and the controller always obeys.
RIGHTS: dict[str, tuple[Right, ...]] = {
    "operator": (
        Right("put", ("teleop", "estop"), "drive (teleop) and stop"),
        Right("query", ("rpc/mode", "rpc/kinematics/*", "rpc/sim", "rpc/bridge"), "modes, manoeuvres, kinematics, "
              "the simulator's and the bridge's RPC"),
        Right("subscribe", ("telemetry", "events", "sim/truth"), "watch"),
        Right("liveliness", ("alive/*",), "see which services run"),
    ),
    "observer": (
        Right("put", ("estop",), "stop the robot"),
        Right("subscribe", ("telemetry", "events", "sim/truth"), "watch"),
        Right("liveliness", ("alive/*",), "see which services run"),
    ),
}


def rights_table() -> str:
    """docs/protocol.md's table of the rights per role (Markdown)."""
    rows = ["| role | action | keys (under `whleaper/<robot id>/`) | for |", "| --- | --- | --- | --- |",
            "| the robot's own processes (loopback TCP) | everything | `**` | the loop, the RPCs, events |"]
    for role, rights in RIGHTS.items():
        for right in rights:
            rows.append(f"| {role} | {right.action} | {', '.join(f'`{k}`' for k in right.keys)} | {right.doc} |")
    return "\n".join(rows)
