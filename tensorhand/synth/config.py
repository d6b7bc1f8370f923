"""Configuration of the ground-truth simulator (:mod:`tensorhand.synth`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from ..errors import InputError

__all__ = ["SimConfig"]


@dataclass
class SimConfig:
    """Everything that defines a simulated session (all random draws follow ``seed``).

    Geometry (SPEC §1): ``n_cameras`` action cameras on a semicircle of radius
    ``camera_distance_mm`` around the hand centre, on the dorsal side, spanning
    ``±camera_span_deg`` around the dorsal normal; the semicircle's plane is
    tilted ``camera_tilt_deg`` toward distal; all cameras aim at the hand centre.

    Attributes:
        n_frames, fps: session length and frame rate.
        n_cameras: C ≥ 1; names ``cam0`` … ``cam{C-1}``; the reference camera is
            the middle one (index ``C // 2``) unless ``reference_camera`` is set.
        handedness: ``"right"`` or ``"left"`` (the left hand is the mirror image).
        layout: bundled layout name or YAML path; ``None`` = ``"<handedness>_hand"``.
        marker_size_mm: printed (true = nominal) marker side.
        camera_distance_mm, camera_span_deg, camera_tilt_deg: rig geometry.
        image_size: (width, height) px.
        focal_px: nominal focal length (px); each camera varies by
            ``intrinsics_variation_rel`` (relative SD) and its principal point by
            ``principal_jitter_px``.
        k1, k2, k3, p1, p2: OpenCV distortion (strong barrel of a wide action cam).
        pixel_noise_px: SD of the Gaussian noise on every corner coordinate.
        mounting_rot_deg: RMS angle of each marker's fixed random mounting rotation.
        mounting_pos_mm: SD (per axis) of each marker's position offset.
        max_view_angle_deg: a marker is visible only if the angle between its
            normal (z) and the direction to the camera is below this.
        fov_margin_px: all four corners must lie this far inside the image.
        min_marker_px: minimum marker size in the image (sqrt of its area, px).
        dropout_prob: probability that a visible entry is randomly lost.
        intrinsics_error_rel: relative SD of a focal-length error in the rig
            handed to the engine (``rig``); 0 = the engine gets the true
            intrinsics. Per-camera marker-size factors (SPEC §4.3) compensate it.
        global_motion_mm, global_motion_deg: amplitude of the smooth whole-hand
            (forearm) motion in front of the cameras.
        motion_scale: scales every joint-angle range (0 = hand stays at rest).
        ease_s: joint angles and global motion ease in from rest over this time.
        seed: random seed.
    """

    n_frames: int = 300
    fps: float = 30.0
    n_cameras: int = 5
    handedness: str = "right"
    layout: str | None = None
    marker_size_mm: float = 9.0
    camera_distance_mm: float = 250.0
    camera_span_deg: float = 70.0
    camera_tilt_deg: float = 20.0
    image_size: tuple[int, int] = (5120, 2880)
    focal_px: float = 1800.0
    intrinsics_variation_rel: float = 0.01
    principal_jitter_px: float = 8.0
    k1: float = -0.30
    k2: float = 0.10
    k3: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    pixel_noise_px: float = 0.3
    mounting_rot_deg: float = 2.0
    mounting_pos_mm: float = 0.5
    max_view_angle_deg: float = 70.0
    fov_margin_px: float = 16.0
    min_marker_px: float = 12.0
    dropout_prob: float = 0.02
    reference_camera: int | None = None
    intrinsics_error_rel: float = 0.0
    global_motion_mm: float = 20.0
    global_motion_deg: float = 15.0
    motion_scale: float = 1.0
    ease_s: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)  # type: ignore[assignment]
        if int(self.n_frames) < 1:
            raise InputError(f"SimConfig.n_frames must be >= 1, got {self.n_frames}")
        if int(self.n_cameras) < 1:
            raise InputError(f"SimConfig.n_cameras must be >= 1, got {self.n_cameras}")
        if self.handedness not in ("right", "left"):
            raise InputError(f"SimConfig.handedness must be 'right' or 'left', got {self.handedness!r}")
        if not self.fps > 0 or not self.marker_size_mm > 0 or not self.focal_px > 0:
            raise InputError("SimConfig: fps, marker_size_mm and focal_px must be positive")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise InputError(f"SimConfig.image_size must be (width, height), got {self.image_size}")
        if not 0 <= self.dropout_prob < 1:
            raise InputError(f"SimConfig.dropout_prob must be in [0, 1), got {self.dropout_prob}")
        if self.pixel_noise_px < 0:
            raise InputError(f"SimConfig.pixel_noise_px must be >= 0, got {self.pixel_noise_px}")
        ref = self.reference_index
        if not 0 <= ref < self.n_cameras:
            raise InputError(f"SimConfig.reference_camera {ref} is not a camera index in [0, {self.n_cameras})")
        self.n_frames, self.n_cameras = int(self.n_frames), int(self.n_cameras)

    @property
    def reference_index(self) -> int:
        return int(self.n_cameras // 2 if self.reference_camera is None else self.reference_camera)

    @property
    def camera_names(self) -> list[str]:
        return [f"cam{j}" for j in range(self.n_cameras)]

    @property
    def layout_name(self) -> str:
        return self.layout if self.layout else f"{self.handedness}_hand"

    @property
    def dist(self) -> tuple[float, float, float, float, float]:
        """Nominal distortion in OpenCV order (k1, k2, p1, p2, k3)."""
        return (self.k1, self.k2, self.p1, self.p2, self.k3)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["image_size"] = list(self.image_size)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "sim_config") -> "SimConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        bad = [k for k in d if k not in known]
        if bad:
            raise InputError(f"{source}: unknown key(s) {bad}; known: {sorted(known)}")
        return cls(**d)

    def replace(self, **changes: Any) -> "SimConfig":
        return dataclasses.replace(self, **changes)


