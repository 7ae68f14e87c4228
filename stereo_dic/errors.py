"""One exception type per kind of failure; each message says what is wrong and what to do."""


class StereoDicError(Exception):
    """Base of every error stereo_dic raises on purpose (the CLI prints it as one line)."""


class InputError(StereoDicError, ValueError):
    """Bad input data: a malformed message, image, file or parameter."""


class MessageConversionError(InputError):
    """A ROS message that cannot be converted (bad encoding, size, step or fields)."""


class BagError(StereoDicError):
    """A bag that cannot be read or written, or lacks the expected topics."""


class CalibrationError(StereoDicError):
    """A calibration that cannot be computed: target not found, too few views, no convergence."""


class TrackingError(StereoDicError):
    """Tracking cannot start (no seed found, empty region of interest)."""
