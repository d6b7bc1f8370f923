"""Reading and writing tensorhand's interchange files (no maths here)."""

from .detections import Detections, load_detections, save_detections
from .rig import CameraModel, Rig, load_rig, save_rig

__all__ = [
    "Detections", "load_detections", "save_detections",
    "CameraModel", "Rig", "load_rig", "save_rig",
]
