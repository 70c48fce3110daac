"""The error types a client of the stack can be told, defined once: for each, its causes and how it
reaches the client. ``docs/protocol.md``'s error table is generated from :data:`ERROR_TYPES`
(``python -m whleaper.wire``), and the services report nothing else (:func:`reportable`).

Two ways an input is refused:

- a JSON query (an RPC) gets a zenoh *error reply* ``{"error": {"type", "message"}}``;
- a binary payload (``state``, ``command``, ``teleop``) is counted by its receiver and dropped:
  nobody is told but the counters (telemetry ``decode_errors``, ``rpc/mode``'s ``errors``, the
  simulator's ``status.decode_errors``, the bridge's ``status.errors``).

Either way the service goes on. The types are classes of :mod:`whleaper.errors`,
:mod:`whleaper.wire.messages` (the decoders') or of the service named (the bridge's motor bus);
``tests/test_protocol.py`` checks that each exists and that every class the decoders and RPC
handlers raise is here.
"""

from __future__ import annotations

from dataclasses import dataclass

from whleaper.errors import InternalError, WhleaperError

#: How an error reaches a client.
REPLY = "error reply"
DROPPED = "counted, dropped"


@dataclass(frozen=True)
class ErrorType:
    name: str  # the class name, as the error reply's ``type`` carries it
    module: str  # where the class is defined
    parent: str  # the documented type it is a kind of ("" for a root)
    delivery: tuple[str, ...]  # REPLY (a JSON query), DROPPED (a binary payload)
    causes: str


ERROR_TYPES: tuple[ErrorType, ...] = (
    ErrorType("InvalidInputError", "whleaper.errors", "", (REPLY,),
              "a query not as its tables say: an unknown `op` or field, a required field left out, a value of "
              "the wrong JSON type or not among its choices, a value out of its range (a joint angle outside "
              "the joint's range, a slope beyond 30°, a push longer than 2 s or over 2000 N, a terrain size), "
              "or a request the service refuses in its state (`lock` outside DAMP and STAND, a manoeuvre "
              "outside SLIDE or one that needs a locked joint, `gains` without `q` while not balancing, the "
              "bridge's `enable` while its emergency stop is latched, `emulate` on real devices)"),
    ErrorType("ShapeMismatchError", "whleaper.errors", "InvalidInputError", (REPLY,),
              "an array of the wrong length (`q` not 10 angles, `force_n` or `size_m` not 3); in a kinematics "
              "query, a value that is not a number"),
    ErrorType("NonFiniteInputError", "whleaper.errors", "InvalidInputError", (REPLY,),
              "a number too large for a double (`1e999` reads as infinity)"),
    ErrorType("UnknownJointError", "whleaper.errors", "", (REPLY,),
              "a joint name the robot does not have (a kinematics `q` given as an object)"),
    ErrorType("UnknownFrameError", "whleaper.errors", "", (REPLY,),
              "a frame name the robot does not have (`fk`'s `frames`)"),
    ErrorType("DecodeError", "whleaper.wire.messages", "InvalidInputError", (REPLY, DROPPED),
              "a query that is not UTF-8 JSON or not a JSON object; a teleop payload with `client_id` 0 or a "
              "`mode_request` above 5"),
    ErrorType("PayloadSizeError", "whleaper.wire.messages", "DecodeError", (DROPPED,),
              "a binary payload whose length is not its layout's"),
    ErrorType("VersionError", "whleaper.wire.messages", "DecodeError", (DROPPED,),
              "a binary payload whose byte 0 (version) is not 1"),
    ErrorType("MessageKindError", "whleaper.wire.messages", "DecodeError", (DROPPED,),
              "a binary payload whose byte 1 (kind) is not the kind its key carries"),
    ErrorType("NonFinitePayloadError", "whleaper.wire.messages", "DecodeError", (REPLY, DROPPED),
              "a binary payload with NaN or ±infinity in `t_s` or a float field (or finite values so large "
              "that their sum overflows); a query with the literal `NaN`, `Infinity` or `-Infinity`"),
    ErrorType("MotorTimeoutError", "services.hardware.motors", "", (REPLY,),
              "`rpc/bridge` `enable`: a motor did not answer 'enter motor mode' within 0.2 s (the message "
              "names the silent ones)"),
    ErrorType("InternalError", "whleaper.errors", "", (REPLY,),
              "the service failed on the request for a reason of its own, a fault in the service (the "
              "message names its exception); the request may be partly applied"),
)

_NAMES = frozenset(e.name for e in ERROR_TYPES)


def reportable(exc: BaseException) -> BaseException:
    """``exc`` as a client is told it: itself if its class is one of :data:`ERROR_TYPES`; else the
    nearest such class it derives from, with its message; else an :class:`InternalError` naming it."""
    for cls in type(exc).__mro__:
        if issubclass(cls, WhleaperError) and cls.__name__ in _NAMES:
            return exc if cls is type(exc) else cls(str(exc))
    return InternalError(f"{type(exc).__name__}: {exc}")
