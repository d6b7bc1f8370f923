"""A kinematic hand model with known joint-angle trajectories (ground truth).

Everything here is built for a **right** hand in the *hand-model frame* H
(origin at the hand centre, on the back of the hand; x distal, y radial,
z dorsal; mm). A left hand is the mirror image (``mirror_left``).

Convention (SPEC §2, §5): every bone frame has the axes of the markers glued
on it: x proximal→distal along the segment, z dorsal, y = z × x (radial on a
right hand). A joint turns the distal bone frame relative to the proximal one
by ``R_rest · J`` with ``J = R_y(β) · R_z(γ) · R_x(α)``: β flexion (about y,
positive = distal segment toward the palm), γ radial deviation (about z,
positive = toward radial), α self-rotation (about x). Mirroring a right hand
through the plane y = 0 turns ``J`` into ``R_y(β) R_z(−γ) R_x(−α)`` — the left
hand's realisation of the same reported angles (β, γ, α).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..layout import HandLayout

__all__ = ["Link", "HAND_MODEL", "JOINT_RANGES_DEG", "HandModel", "joint_rotations", "mirror_left",
           "smooth_trajectories", "ease", "mm", "mv"]


def _rot(beta: float = 0.0, gamma: float = 0.0, alpha: float = 0.0) -> np.ndarray:
    """R_y(β) R_z(γ) R_x(α) from degrees (intrinsic 'YZX')."""
    return Rotation.from_euler("YZX", [beta, gamma, alpha], degrees=True).as_matrix()


@dataclass(frozen=True)
class Link:
    """One bone of the model and how it hangs on its parent.

    Attributes:
        name: segment name (as in the layouts: MC1 … DP5, FA).
        parent: parent segment name (``None`` for the root, the forearm).
        kind: joint kind keying :data:`JOINT_RANGES_DEG`; ``None`` = rigid
            (the metacarpals 2, 4, 5 hang rigidly on MC3).
        a: joint centre in the parent bone frame (mm).
        rest_deg: rest offset (β, γ, α) in degrees, ``R_rest = R_y R_z R_x``.
        b: this bone's origin seen from the joint centre, in this bone's frame (mm).
        length: bone length (mm); the next joint sits at (length, 0, 0).
        marker_x: x of the proximal and distal marker centres (mm, bone frame).
        marker_h: height of the markers above the bone axis (dorsal, mm).
    """

    name: str
    parent: str | None
    kind: str | None
    a: tuple[float, float, float]
    rest_deg: tuple[float, float, float]
    b: tuple[float, float, float]
    length: float
    marker_x: tuple[float, float]
    marker_h: float


def _mx(length: float) -> tuple[float, float]:
    """Marker pair spread along a bone: centres >= 10 mm apart, half the length on long bones."""
    d = max(10.0, 0.5 * length)
    return (0.5 * (length - d), 0.5 * (length + d))


def _finger(n: int, mc: float, pp: float, mp: float, dp: float) -> list[Link]:
    return [
        Link(f"PP{n}", f"MC{n}", "MCP", (mc, 0, 0), (0, 0, 0), (0, 0, 0), pp, _mx(pp), 7.0),
        Link(f"MP{n}", f"PP{n}", "PIP", (pp, 0, 0), (0, 0, 0), (0, 0, 0), mp, _mx(mp), 6.0),
        Link(f"DP{n}", f"MP{n}", "DIP", (mp, 0, 0), (0, 0, 0), (0, 0, 0), dp, _mx(dp), 5.5),
    ]


#: Wrist rotation centre in H at rest (mm).
WRIST_CENTRE_H = (-65.0, 0.0, -8.0)

#: The right-hand model, parents before children. Lengths from adult hand anthropometry.
HAND_MODEL: tuple[Link, ...] = tuple([
    Link("FA", None, None, WRIST_CENTRE_H, (0, 0, 0), (0, 0, 0), 0.0, (-48.0, -24.0), 14.0),
    Link("MC3", "FA", "wrist", (0, 0, 0), (0, 0, 0), (18.0, 0, 4.0), 65.0, _mx(65.0), 7.0),
    # metacarpals fan out (γ) and follow the transverse arch (α): MC3 and MC4 are not parallel
    Link("MC2", "MC3", None, (1.0, 11.0, -1.0), (0, 6.0, -8.0), (0, 0, 0), 68.0, _mx(68.0), 7.0),
    Link("MC4", "MC3", None, (-2.0, -10.0, -1.5), (0, -6.0, 8.0), (0, 0, 0), 58.0, _mx(58.0), 7.0),
    Link("MC5", "MC3", None, (-5.0, -19.0, -4.0), (3.0, -12.0, 15.0), (0, 0, 0), 54.0, _mx(54.0), 6.5),
    # thumb: based radially, palmarly and proximally of MC2, flexed, abducted and pronated
    Link("MC1", "MC2", "TMC", (-8.0, 10.0, -14.0), (25.0, 40.0, -55.0), (0, 0, 0), 45.0, _mx(45.0), 8.0),
    Link("PP1", "MC1", "thumb_MP", (45.0, 0, 0), (0, 0, 0), (0, 0, 0), 32.0, _mx(32.0), 7.0),
    Link("DP1", "PP1", "thumb_IP", (32.0, 0, 0), (0, 0, 0), (0, 0, 0), 25.0, _mx(25.0), 6.0),
    *_finger(2, 68.0, 42.0, 25.0, 18.0),
    *_finger(3, 65.0, 45.0, 27.0, 19.0),
    *_finger(4, 58.0, 42.0, 26.0, 19.0),
    *_finger(5, 54.0, 34.0, 19.0, 17.0),
])

#: Trajectory ranges (low, high) in degrees of (flexion, radial deviation, self-rotation) per joint kind.
JOINT_RANGES_DEG: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "MCP": ((-10.0, 80.0), (-15.0, 15.0), (-5.0, 5.0)),
    "PIP": ((0.0, 90.0), (-2.0, 2.0), (-3.0, 3.0)),
    "DIP": ((0.0, 60.0), (-2.0, 2.0), (-3.0, 3.0)),
    "TMC": ((-10.0, 30.0), (-10.0, 20.0), (-8.0, 8.0)),
    "thumb_MP": ((-5.0, 45.0), (-5.0, 5.0), (-5.0, 5.0)),
    "thumb_IP": ((-5.0, 60.0), (-2.0, 2.0), (-3.0, 3.0)),
    "wrist": ((-40.0, 40.0), (-15.0, 20.0), (-3.0, 3.0)),
}


def ease(t_s: np.ndarray, ease_s: float) -> np.ndarray:
    """Smoothstep from 0 at t = 0 to 1 at t = ease_s (C¹), (F,) → (F,)."""
    if ease_s <= 0:
        return np.ones_like(t_s)
    u = np.clip(t_s / ease_s, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def smooth_trajectories(
    t_s: np.ndarray, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator, ease_s: float,
    freq_hz: tuple[float, float] = (0.07, 0.35),
) -> np.ndarray:
    """Smooth trajectories easing in from 0, then sweeping [lo, hi].

    Args:
        t_s: (F,) times (s).
        lo, hi: (*S) ranges; one trajectory per element, each with its own
            random frequency in ``freq_hz`` and phase.

    Returns:
        (F, *S) values: ``ease(t) · (m + a · sin(2π f t + φ))``, m, a the
        range's midpoint and half-width (0 at t = 0).
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    f = rng.uniform(*freq_hz, size=lo.shape)
    ph = rng.uniform(0, 2 * np.pi, size=lo.shape)
    m, a = 0.5 * (lo + hi), 0.5 * (hi - lo)
    t = t_s.reshape((-1,) + (1,) * lo.ndim)
    return ease(t_s, ease_s).reshape(t.shape) * (m + a * np.sin(2 * np.pi * f * t + ph))


def joint_rotations(angles_deg: np.ndarray) -> np.ndarray:
    """(…, 3) (β, γ, α) deg → (…, 3, 3) ``R_y(β) R_z(γ) R_x(α)`` (intrinsic 'YZX'; closed form)."""
    a = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    cb, sb = np.cos(a[..., 0]), np.sin(a[..., 0])
    cg, sg = np.cos(a[..., 1]), np.sin(a[..., 1])
    ca, sa = np.cos(a[..., 2]), np.sin(a[..., 2])
    R = np.empty(a.shape[:-1] + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 0, 2] = cb * cg, sb * sa - cb * sg * ca, cb * sg * sa + sb * ca
    R[..., 1, 0], R[..., 1, 1], R[..., 1, 2] = sg, cg * ca, -cg * sa
    R[..., 2, 0], R[..., 2, 1], R[..., 2, 2] = -sb * cg, sb * sg * ca + cb * sa, cb * ca - sb * sg * sa
    return R


def mm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Batched 3×3 products ``A @ B`` (…, 3, 3), broadcasting; float64.

    Done by torch's batched matmul: several times faster on CPU than NumPy's
    einsum/matmul over millions of tiny matrices.
    """
    return torch.matmul(_t(A), _t(B)).numpy()


def mv(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched ``A @ v``: (…, 3, 3), (…, 3) → (…, 3), broadcasting."""
    return torch.matmul(_t(A), _t(v).unsqueeze(-1)).squeeze(-1).numpy()


def _t(x: np.ndarray) -> torch.Tensor:
    x = np.asarray(x, dtype=np.float64)
    if not x.flags.writeable or not x.flags.c_contiguous:
        x = np.ascontiguousarray(x).copy() if not x.flags.writeable else np.ascontiguousarray(x)
    return torch.from_numpy(x)


#: Sign pattern of ``S R S`` with S = diag(1, −1, 1) (mirror through y = 0).
_MIRROR_R = np.array([[1.0, -1.0, 1.0], [-1.0, 1.0, -1.0], [1.0, -1.0, 1.0]])
_MIRROR_P = np.array([1.0, -1.0, 1.0])


def mirror_left(R: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror poses through the plane y = 0 of H, keeping frames right-handed.

    ``R → S R S`` and ``p → S p`` with S = diag(1, −1, 1): x (distal) and z
    (dorsal) are mirrored, y is mirrored and negated, so it points ulnarly.

    Args:
        R: (…, 3, 3) rotations, p: (…, 3) positions, in H.
    """
    return R * _MIRROR_R, p * _MIRROR_P


class HandModel:
    """The model resolved against a layout: which links drive which layout joints.

    Attributes:
        links: the model's links (:data:`HAND_MODEL`).
        layout: the hand layout (segment names must be the model's).
        joint_links: for each layout joint, the index of the link it measures, or −1.
        marker_local: (M, 3) marker centres in their bone frames (before mounting errors),
            in layout marker order (``layout.marker_ids``).
        marker_bone: (M,) link index of each layout marker.
    """

    def __init__(self, layout: HandLayout, links: tuple[Link, ...] = HAND_MODEL) -> None:
        self.links = links
        self.layout = layout
        index = {l.name: i for i, l in enumerate(links)}
        missing = [s for s in layout.segments if s not in index]
        if missing:
            raise InputError(
                f"layout {layout.name!r}: the simulator's hand model has no segment(s) {missing} "
                f"(it models {sorted(index)})")
        self.index = index
        jl = []
        for j in layout.joints:
            i = index[j.distal]
            jl.append(i if links[i].parent == j.proximal and links[i].kind is not None else -1)
        self.joint_links = np.array(jl, dtype=np.int64)
        loc, bone = [], []
        for name, seg in layout.segments.items():
            link = links[index[name]]
            for x in link.marker_x:
                loc.append((x, 0.0, link.marker_h))
                bone.append(index[name])
        self.marker_local = np.array(loc, dtype=np.float64)
        self.marker_bone = np.array(bone, dtype=np.int64)

    @property
    def jointed_links(self) -> list[int]:
        return [i for i, l in enumerate(self.links) if l.kind is not None]

    def default_trajectories(self, t_s: np.ndarray, rng: np.random.Generator, ease_s: float,
                             scale: float = 1.0) -> np.ndarray:
        """(F, L, 3) joint angles (β, γ, α) deg of every link (0 for rigid links)."""
        L = len(self.links)
        lo, hi = np.zeros((L, 3)), np.zeros((L, 3))
        for i, l in enumerate(self.links):
            if l.kind is not None:
                r = np.array(JOINT_RANGES_DEG[l.kind]) * scale
                lo[i], hi[i] = r[:, 0], r[:, 1]
        out = smooth_trajectories(t_s, lo, hi, rng, ease_s)
        return out

    def forward(self, angles_deg: np.ndarray, R_root: np.ndarray, p_root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics of all bones.

        Args:
            angles_deg: (F, L, 3) joint angles (β, γ, α) per link (right-hand convention).
            R_root: (F, 3, 3) forearm bone frame → H.
            p_root: (F, 3) forearm bone origin (wrist centre) in H, mm.

        Returns:
            R: (F, L, 3, 3) bone frame → H; p: (F, L, 3) bone origins in H (mm).
        """
        F, L = angles_deg.shape[:2]
        jointed = [i for i, l in enumerate(self.links) if l.kind is not None]
        J = dict(zip(jointed, np.moveaxis(joint_rotations(angles_deg[:, jointed]), 1, 0)))
        Rs: list[np.ndarray] = []
        ps: list[np.ndarray] = []
        for l in self.links:
            if l.parent is None:
                Rs.append(np.ascontiguousarray(R_root, dtype=np.float64))
                ps.append(np.ascontiguousarray(p_root, dtype=np.float64))
                continue
            k = self.index[l.parent]
            Rp, pp = Rs[k], ps[k]
            Rr = _rot(*l.rest_deg)
            Rc = mm(Rp, Rr) if l.kind is None else mm(Rp, mm(Rr, J[len(Rs)]))
            Rs.append(Rc)
            ps.append(pp + mv(Rp, np.asarray(l.a, float)) + mv(Rc, np.asarray(l.b, float)))
        R, p = np.stack(Rs, axis=1), np.stack(ps, axis=1)
        return R, p

    def layout_joint_angles(self, link_angles_deg: np.ndarray) -> np.ndarray:
        """(F, L, 3) link angles → (F, J, 3) of the layout's joints (NaN where a joint is no model link)."""
        out = link_angles_deg[:, np.maximum(self.joint_links, 0)].copy()
        out[:, self.joint_links < 0] = np.nan
        return out

    def link_angles_from_joints(self, joint_angles: dict[str, np.ndarray], F: int) -> np.ndarray:
        """Joint angles given by layout joint name ((F, 3) or (3,) deg each) → (F, L, 3); others 0."""
        out = np.zeros((F, len(self.links), 3))
        names = {j.name: i for i, j in enumerate(self.layout.joints)}
        for name, v in joint_angles.items():
            if name not in names:
                raise InputError(f"joint_angles_deg: unknown joint {name!r}; layout joints: {list(names)}")
            li = self.joint_links[names[name]]
            if li < 0:
                raise InputError(f"joint_angles_deg: joint {name!r} is not a joint of the simulator's hand model")
            v = np.asarray(v, dtype=np.float64)
            if v.shape not in ((3,), (F, 3)):
                raise InputError(f"joint_angles_deg[{name!r}]: expected shape (3,) or ({F}, 3), got {v.shape}")
            out[:, li] = v
        return out
