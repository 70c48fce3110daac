"""What travels between the processes: the binary and JSON messages, the key space, every RPC's
request fields and reply keys (``schema``), the error types a client is told (``error_types``), the
kinematics RPC's answers, and MCAP recordings of it all (docs/protocol.md, generated from these in
part; docs/design.md §2)."""

from whleaper.wire.keys import Keys, check_robot_id
from whleaper.wire.messages import (
                                    Command,
                                    DecodeError,
                                    Mode,
                                    State,
                                    Teleop,
                                    decode_command,
                                    decode_json,
                                    decode_state,
                                    decode_telemetry,
                                    decode_teleop,
                                    encode_command,
                                    encode_json,
                                    encode_state,
                                    encode_teleop,
)

__all__ = ["Command", "DecodeError", "Keys", "Mode", "State", "Teleop", "check_robot_id", "decode_command",
           "decode_json", "decode_state", "decode_telemetry", "decode_teleop", "encode_command", "encode_json",
           "encode_state", "encode_teleop"]
