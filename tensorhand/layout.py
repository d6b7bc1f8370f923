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
import yaml

from .errors import InputError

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


def layout_from_dict(d: dict, source: str = "layout") -> HandLayout:
    """Validate a parsed layout config; errors name the file and the key."""
    if not isinstance(d, dict):
        raise InputError(f"{source}: top level must be a mapping")
    for k in ("handedness", "segments", "joints"):
        if k not in d:
            raise InputError(f"{source}: missing key {k!r}")
    hand = d["handedness"]
    if hand not in ("right", "left"):
        raise InputError(f"{source}: handedness must be 'right' or 'left', got {hand!r}")
    segs: dict[str, Segment] = {}
    for name, s in (d["segments"] or {}).items():
        try:
            segs[str(name)] = Segment(str(name), str(s.get("ray", "")), int(s["proximal"]), int(s["distal"]))
        except (KeyError, TypeError, ValueError, AttributeError):
            raise InputError(f"{source}: segments.{name} needs integer 'proximal' and 'distal' marker IDs") from None
    ids = [m for s in segs.values() for m in (s.proximal_marker, s.distal_marker)]
    dup = sorted({m for m in ids if ids.count(m) > 1})
    if dup:
        raise InputError(f"{source}: marker IDs {dup} are used by more than one segment slot")
    joints = []
    for i, j in enumerate(d["joints"] or []):
        where = f"{source}: joints[{i}]"
        try:
            name, prx, dis = str(j["name"]), str(j["proximal"]), str(j["distal"])
        except (KeyError, TypeError):
            raise InputError(f"{where} needs 'name', 'proximal' and 'distal'") from None
        for seg in (prx, dis):
            if seg not in segs:
                raise InputError(f"{where} ({name}): segment {seg!r} is not defined in 'segments'")
        dofs = tuple(j.get("dofs", ["flex_ext"]))
        bad = [x for x in dofs if x not in DOFS]
        if bad:
            raise InputError(f"{where} ({name}): unknown DOF(s) {bad}; known: {list(DOFS)}")
        lim = {}
        for k, v in (j.get("limits_deg") or {}).items():
            if k not in DOFS or len(v) != 2 or not float(v[0]) < float(v[1]):
                raise InputError(f"{where} ({name}): limits_deg.{k} must be [low, high] with low < high")
            lim[k] = (float(v[0]), float(v[1]))
        joints.append(Joint(name, prx, dis, dofs, lim))
    names = [j.name for j in joints]
    if len(set(names)) != len(names):
        raise InputError(f"{source}: duplicate joint names")
    hf = d.get("hand_frame") or {}
    hx, hp = str(hf.get("x_segment", "MC3")), str(hf.get("plane_segment", "MC4"))
    for seg in (hx, hp):
        if seg not in segs:
            raise InputError(f"{source}: hand_frame segment {seg!r} is not defined in 'segments'")
    return HandLayout(str(d.get("name", Path(source).stem)), hand, segs, tuple(joints), hx, hp)


def load_layout(name_or_path: str | os.PathLike = "right_hand") -> HandLayout:
    """Load a layout by bundled name (``right_hand``, ``left_hand``) or YAML path."""
    p = Path(name_or_path)
    if not p.suffix:
        cand = LAYOUT_DIR / f"{p.name}.yaml"
        if not cand.exists():
            known = sorted(x.stem for x in LAYOUT_DIR.glob("*.yaml"))
            raise InputError(f"unknown layout {str(name_or_path)!r}: bundled layouts are {known}, or give a YAML path")
        p = cand
    if not p.exists():
        raise InputError(f"{p}: layout file not found")
    try:
        d = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise InputError(f"{p}: not valid YAML ({e})") from e
    return layout_from_dict(d, str(p))
