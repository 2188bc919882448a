"""evlcal.service: the recording model, the calibration engine and the zenoh node."""

from .camera import CameraModel
from .errors import EvlcalError
from .recording import EventArray, LidarInfo, LidarPoints, MemoryRecording, Recording

__all__ = ["CameraModel", "EvlcalError", "EventArray", "LidarInfo", "LidarPoints", "MemoryRecording", "Recording"]
