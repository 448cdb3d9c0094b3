"""The one root of the errors zslam shows a user, at the bottom of the stack so that every layer
(schemas, nodes, commands) raises the same kind. A :class:`ZslamError` is printed as one line that
says what went wrong and what to do, with exit code 2; anything else is a bug, printed with its
traceback, exit code 1."""


class ZslamError(Exception):
    """A failure to show the user as one line (no traceback unless -v)."""


class SchemaError(ZslamError, ValueError):
    """A payload that is not a valid message of the expected type (the reason is the message)."""


class ScenarioError(ZslamError, ValueError):
    """A scenario file that cannot be read or is invalid (one-line reason)."""


class LogError(ZslamError):
    """A log file that cannot be read at all (one-line reason)."""


class DatasetError(ZslamError, ValueError):
    """Malformed dataset input: names the file, the line and the reason."""


class CalibrationError(ZslamError, ValueError):
    """A calibration file that cannot be read or is invalid, or a fit without the data it needs."""
