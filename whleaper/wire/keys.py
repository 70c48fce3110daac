"""Key expressions of one robot, defined once. Everything lives under ``whleaper/<robot id>/``."""

from __future__ import annotations

import re
from dataclasses import dataclass

from whleaper.errors import InvalidInputError

_ROBOT_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")

#: Queries of the kinematics RPC (``rpc/kinematics/<query>``).
KINEMATICS_QUERIES = ("fk", "ik", "pendulum", "com", "limits", "gains")


def check_robot_id(robot_id: str) -> str:
    if not isinstance(robot_id, str) or not _ROBOT_ID.match(robot_id):
        raise InvalidInputError(f"robot id {robot_id!r}: use 1 to 64 letters, digits, '_' or '-'")
    return robot_id


@dataclass(frozen=True)
class Keys:
    robot_id: str

    def __post_init__(self):
        check_robot_id(self.robot_id)

    @property
    def prefix(self) -> str:
        return f"whleaper/{self.robot_id}"

    @property
    def state(self) -> str:  # robot side → controller, 1 kHz, binary
        return f"{self.prefix}/state"

    @property
    def command(self) -> str:  # controller → robot side, 1 kHz, binary
        return f"{self.prefix}/command"

    @property
    def teleop(self) -> str:  # clients → controller, ~50 Hz, binary
        return f"{self.prefix}/teleop"

    @property
    def estop(self) -> str:  # any client → controller: an emergency stop, always obeyed (JSON)
        return f"{self.prefix}/estop"

    @property
    def telemetry(self) -> str:  # controller → observers, 100 Hz, binary
        return f"{self.prefix}/telemetry"

    @property
    def events(self) -> str:  # any service → observers, JSON
        return f"{self.prefix}/events"

    def kinematics(self, query: str) -> str:  # controller queryable, JSON
        return f"{self.prefix}/rpc/kinematics/{query}"

    @property
    def mode(self) -> str:  # controller queryable, JSON
        return f"{self.prefix}/rpc/mode"

    @property
    def truth(self) -> str:  # simulator → observers, 100 Hz, JSON: ground truth for scenarios
        return f"{self.prefix}/sim/truth"

    @property
    def bridge(self) -> str:  # hardware bridge queryable, JSON
        return f"{self.prefix}/rpc/bridge"

    @property
    def sim(self) -> str:  # simulator queryable, JSON
        return f"{self.prefix}/rpc/sim"

    def alive(self, service: str) -> str:  # liveliness token of a running service
        return f"{self.prefix}/alive/{service}"
