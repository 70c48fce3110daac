"""Typed errors of the Whleaper library.

Every failure a caller can act on has its own class, so a service can count and report it
precisely instead of parsing a message. All derive from :class:`WhleaperError`.
"""


class WhleaperError(Exception):
    """Base class of every error raised by the whleaper library."""


class InvalidInputError(WhleaperError, ValueError):
    """An input array or value is unusable (see the subclasses)."""


class NonFiniteInputError(InvalidInputError):
    """An input contains NaN or +/-inf."""


class ShapeMismatchError(InvalidInputError):
    """An input array has the wrong length or shape."""


class UnknownJointError(WhleaperError, KeyError):
    """A joint name is not part of the robot model."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else "unknown joint"


class UnknownFrameError(WhleaperError, KeyError):
    """A frame name is not part of the robot model."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown frame"


class ModelConfigurationError(WhleaperError):
    """A robot description does not match its configuration (e.g. a missing wheel joint)."""


class MissingWheelJointError(ModelConfigurationError):
    """A wheel joint named in the configuration is not in the URDF."""


class ParameterError(WhleaperError):
    """The robot parameter file is malformed or inconsistent."""


class InternalError(WhleaperError):
    """A service failed on a request for a reason of its own (a fault in the service, not in the
    request): what a client is told instead of the service's private exception class
    (``whleaper.wire.error_types``)."""
