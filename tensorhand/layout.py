"""Hand layouts: marker IDs → segments → joints (SPEC §5), from YAML configs.

A layout is plain data; the engine turns it into index tensors over the
detections' marker axis with :meth:`HandLayout.indices`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import InputError
from .io._files import as_int, as_number, as_str, check_keys, read_yaml, type_name

__all__ = ["Segment", "Joint", "HandLayout", "LayoutIndices", "load_layout", "DOFS", "LAYOUT_DIR"]

DOFS = ("flex_ext", "rad_uln", "self_rot")
LAYOUT_DIR = Path(__file__).resolve().parent / "_configs" / "layouts"


@dataclass(frozen=True)
class Segment:
    name: str
    ray: str
    proximal_marker: int
    distal_marker: int


@dataclass(frozen=True)
class Joint:
    name: str
    proximal: str
    distal: str
    dofs: tuple[str, ...]
    limits_deg: dict[str, tuple[float, float]] = field(default_factory=dict, hash=False, compare=False)


@dataclass(frozen=True)
class LayoutIndices:
    """A layout resolved against a detections' marker axis (indices into M).

    Attributes:
        seg_prox, seg_dist: int (S,) marker slots of each segment's proximal / distal marker.
        joint_prox, joint_dist: int (J,) segment indices of each joint.
        hand_x, hand_plane: segment indices defining CS_hand.
        handedness_sign: +1 right hand, -1 left hand.
    """

    seg_prox: np.ndarray
    seg_dist: np.ndarray
    joint_prox: np.ndarray
    joint_dist: np.ndarray
    hand_x: int
    hand_plane: int
    handedness_sign: float


@dataclass(frozen=True)
class HandLayout:
    """Segments and joints of one hand.

    Convention: ``handedness`` ``"left"`` means marker y-axes point ulnarly;
    the engine flips rad_uln and self_rot (and mirrors CS_hand) so reported
    angles have flexion and radial deviation positive for both hands.
    """

    name: str
    handedness: str
    segments: dict[str, Segment]
    joints: tuple[Joint, ...]
    hand_x_segment: str = "MC3"
    hand_plane_segment: str = "MC4"

    @property
    def marker_ids(self) -> list[int]:
        return [m for s in self.segments.values() for m in (s.proximal_marker, s.distal_marker)]

    @property
    def segment_names(self) -> list[str]:
        return list(self.segments)

    @property
    def handedness_sign(self) -> float:
        return 1.0 if self.handedness == "right" else -1.0

    def mirrored(self) -> "HandLayout":
        """The same layout for the other hand."""
        other = "left" if self.handedness == "right" else "right"
        name = self.name.replace(self.handedness, other) if self.handedness in self.name else f"{self.name}_{other}"
        return HandLayout(name, other, self.segments, self.joints, self.hand_x_segment, self.hand_plane_segment)

    def indices(self, marker_ids: Sequence[int], source: str = "detections") -> LayoutIndices:
        """Resolve segment markers to slots of ``marker_ids``.

        Markers of the layout missing from ``marker_ids`` raise ``InputError``
        naming them; detected markers not in the layout are ignored by the
        caller (see :func:`tensorhand.engine.compute_angles`).
        """
        slot = {int(m): i for i, m in enumerate(marker_ids)}
        missing = [m for m in self.marker_ids if m not in slot]
        if missing:
            raise InputError(
                f"{source}: marker IDs {missing} of layout {self.name!r} are not in the detections' marker_ids")
        names = self.segment_names
        seg_i = {n: i for i, n in enumerate(names)}
        return LayoutIndices(
            seg_prox=np.array([slot[s.proximal_marker] for s in self.segments.values()], dtype=np.int64),
            seg_dist=np.array([slot[s.distal_marker] for s in self.segments.values()], dtype=np.int64),
            joint_prox=np.array([seg_i[j.proximal] for j in self.joints], dtype=np.int64),
            joint_dist=np.array([seg_i[j.distal] for j in self.joints], dtype=np.int64),
            hand_x=seg_i[self.hand_x_segment],
            hand_plane=seg_i[self.hand_plane_segment],
            handedness_sign=self.handedness_sign,
        )


_TOP_KEYS = ("name", "handedness", "hand_frame", "segments", "joints", "notes")
_SEGMENT_KEYS = ("ray", "proximal", "distal")
_JOINT_KEYS = ("name", "proximal", "distal", "dofs", "limits_deg")
_FRAME_KEYS = ("x_segment", "plane_segment")


def _segment(name: str, s: object, where: str) -> Segment:
    if not isinstance(s, dict):
        raise InputError(f"{where}: must be a mapping {{ray, proximal, distal}}, got {type_name(s)}")
    check_keys(s, _SEGMENT_KEYS, where, required=("proximal", "distal"))
    ray = as_str(s["ray"], f"{where}.ray") if "ray" in s else ""
    prox = as_int(s["proximal"], f"{where}.proximal (marker ID)", low=0)
    dist = as_int(s["distal"], f"{where}.distal (marker ID)", low=0)
    return Segment(name, ray, prox, dist)


def _joint(j: object, segs: dict[str, Segment], where: str) -> Joint:
    if not isinstance(j, dict):
        raise InputError(f"{where}: must be a mapping {{name, proximal, distal, dofs, limits_deg}}, got {type_name(j)}")
    if isinstance(j.get("name"), str):
        where = f"{where} ({j['name']})"
    check_keys(j, _JOINT_KEYS, where, required=("name", "proximal", "distal"))
    name = as_str(j["name"], f"{where}.name")
    prx = as_str(j["proximal"], f"{where}.proximal")
    dis = as_str(j["distal"], f"{where}.distal")
    for seg in (prx, dis):
        if seg not in segs:
            raise InputError(f"{where}: segment {seg!r} is not defined in 'segments'")
    if prx == dis:
        raise InputError(f"{where}: proximal and distal are the same segment {prx!r}")
    dofs_v = j.get("dofs", ["flex_ext"])
    if not isinstance(dofs_v, list) or not dofs_v:
        raise InputError(f"{where}.dofs: expected a non-empty list out of {list(DOFS)}, got {type_name(dofs_v)}")
    bad = [x for x in dofs_v if x not in DOFS]
    if bad:
        raise InputError(f"{where}: unknown DOF(s) {bad}; known: {list(DOFS)}")
    if len(set(dofs_v)) != len(dofs_v):
        raise InputError(f"{where}.dofs: a DOF is listed twice: {dofs_v}")
    lim_v = j.get("limits_deg") or {}
    if not isinstance(lim_v, dict):
        raise InputError(f"{where}.limits_deg: expected a mapping dof -> [low, high], got {type_name(lim_v)}")
    check_keys(lim_v, DOFS, f"{where}.limits_deg", what="DOF")
    lim = {}
    for k, v in lim_v.items():
        w = f"{where}.limits_deg.{k}"
        if not isinstance(v, list) or len(v) != 2:
            raise InputError(f"{w}: must be [low, high] in degrees, got {type_name(v)}")
        lo, hi = (as_number(x, w, low=-180.0, high=180.0) for x in v)
        if not lo < hi:
            raise InputError(f"{w}: must be [low, high] with low < high, got {v}")
        lim[k] = (lo, hi)
    return Joint(name, prx, dis, tuple(dofs_v), lim)


def layout_from_dict(d: dict, source: str = "layout") -> HandLayout:
    """Validate a parsed layout config; errors name the file and the key.

    Strict: an unknown key anywhere (``dof:``, ``limit_deg``, ``hand_frme``) is
    an error naming it and the nearest known key, never silently ignored; marker
    IDs are non-negative integers, limits finite degrees in [-180, 180].
    """
    if not isinstance(d, dict):
        raise InputError(f"{source}: top level must be a mapping, got {type_name(d)}")
    check_keys(d, _TOP_KEYS, source, required=("handedness", "segments", "joints"))
    hand = d["handedness"]
    if hand not in ("right", "left"):
        raise InputError(f"{source}: handedness must be 'right' or 'left', got {hand!r}")
    segs_d = d["segments"]
    if not isinstance(segs_d, dict) or not segs_d:
        raise InputError(f"{source}: key 'segments' must be a non-empty mapping name -> {{ray, proximal, distal}}")
    segs = {str(n): _segment(str(n), s, f"{source}: segments.{n}") for n, s in segs_d.items()}
    ids = [m for s in segs.values() for m in (s.proximal_marker, s.distal_marker)]
    dup = sorted({m for m in ids if ids.count(m) > 1})
    if dup:
        raise InputError(f"{source}: marker IDs {dup} are used by more than one segment slot")
    joints_d = d["joints"]
    if not isinstance(joints_d, list) or not joints_d:
        raise InputError(f"{source}: key 'joints' must be a non-empty list of {{name, proximal, distal, dofs}}")
    joints = [_joint(j, segs, f"{source}: joints[{i}]") for i, j in enumerate(joints_d)]
    names = [j.name for j in joints]
    if len(set(names)) != len(names):
        raise InputError(f"{source}: duplicate joint names {sorted({n for n in names if names.count(n) > 1})}")
    hf = d.get("hand_frame") or {}
    if not isinstance(hf, dict):
        raise InputError(f"{source}: key 'hand_frame' must be a mapping {{x_segment, plane_segment}}")
    check_keys(hf, _FRAME_KEYS, f"{source}: hand_frame")
    hx = as_str(hf.get("x_segment", "MC3"), f"{source}: hand_frame.x_segment")
    hp = as_str(hf.get("plane_segment", "MC4"), f"{source}: hand_frame.plane_segment")
    for seg in (hx, hp):
        if seg not in segs:
            raise InputError(f"{source}: hand_frame segment {seg!r} is not defined in 'segments'")
    if hx == hp:
        raise InputError(f"{source}: hand_frame x_segment and plane_segment must differ (both {hx!r})")
    name = d.get("name", Path(source).stem)
    if not isinstance(name, (str, int)) or isinstance(name, bool):
        raise InputError(f"{source}: key 'name' must be a string, got {type_name(name)}")
    return HandLayout(str(name), hand, segs, tuple(joints), hx, hp)


def load_layout(name_or_path: str | os.PathLike = "right_hand") -> HandLayout:
    """Load a layout by bundled name (``right_hand``, ``left_hand``) or YAML path."""
    p = Path(name_or_path)
    if not p.suffix:
        cand = LAYOUT_DIR / f"{p.name}.yaml"
        if not cand.exists():
            known = sorted(x.stem for x in LAYOUT_DIR.glob("*.yaml"))
            raise InputError(f"unknown layout {str(name_or_path)!r}: bundled layouts are {known}, or give a YAML path")
        p = cand
    return layout_from_dict(read_yaml(p, "layout file"), str(p))
