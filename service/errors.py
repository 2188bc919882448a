"""Error types of evlcal.

Every subsystem raises its own subclass of :class:`EvlcalError`.  The CLI turns
any of them into one line on stderr and exit status 2 (bad input); the zenoh
node turns them into ``reply_err`` payloads and per-rig counters.  Messages
name the file, topic, field and offending value so a user can act on them.
"""

from __future__ import annotations

__all__ = [
    "EvlcalError",
    "RecordingError",
    "CameraModelError",
    "ReaderError",
    "WireError",
    "EdgeError",
    "MotionError",
    "RegistrationError",
    "CalibrationError",
    "ServiceError",
    "SimulationError",
]


class EvlcalError(Exception):
    """Base of every error evlcal raises on purpose."""


class RecordingError(EvlcalError):
    """Malformed or inconsistent recording data (arrays, time ranges)."""


class CameraModelError(EvlcalError):
    """Invalid camera intrinsics or distortion parameters."""


class ReaderError(RecordingError):
    """A file could not be read: format, topic, message type or field problems."""


class WireError(EvlcalError):
    """A wire-format packet could not be encoded or decoded."""


class EdgeError(EvlcalError):
    """Edge extraction from the static cloud failed."""


class MotionError(EvlcalError):
    """Contrast maximisation / event window problems."""


class RegistrationError(EvlcalError):
    """Deskewing or GICP registration problems."""


class CalibrationError(EvlcalError):
    """The joint estimation could not run or produced no usable result."""


class ServiceError(EvlcalError):
    """Zenoh service, protocol or store problems."""


class SimulationError(EvlcalError):
    """Invalid simulator scene or parameters."""
