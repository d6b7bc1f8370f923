"""The camera graph of a rig: which cameras reach the reference through shared views, and by which path.

One copy for the closed-form intercalibration (:func:`tensorhand.intercalib.intercalibrate`, which chains
pairwise fits along the paths) and the bundle adjustment (:mod:`tensorhand.ba`, which refines only the
cameras linked to the reference).

Convention: cameras are indices 0..C−1; an edge a–b exists where ``usable[a, b]``; its cost is
``1 / n_shared[a, b]`` (a pair that shares more observations is a shorter, surer link).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import dijkstra

from .._checks import check_shape

__all__ = ["camera_paths", "linked_cameras"]


def camera_paths(usable: np.ndarray, n_shared: np.ndarray, reference: int) -> list[list[int]]:
    """Each camera's cheapest path to the reference (Dijkstra over ``Σ 1 / n_shared``).

    Args:
        usable: bool (C, C) pairs that may be chained (``usable[a, b]``: camera a can be mapped through b).
        n_shared: (C, C) shared observations of each pair (positive where usable).
        reference: index of the reference camera.

    Returns:
        For every camera the camera indices from it to the reference (``[reference]`` for the reference,
        ``[]`` where it is not reachable).

    Examples:
        >>> import numpy as np
        >>> n = np.array([[0, 20, 0], [20, 0, 30], [0, 30, 0]])
        >>> camera_paths(n >= 12, n, reference=0)
        [[0], [1, 0], [2, 1, 0]]
        >>> camera_paths(n >= 25, n, reference=0)
        [[0], [], []]
    """
    s = check_shape(usable, "C C", "usable")
    check_shape(n_shared, "C C", "n_shared", s)
    usable = np.asarray(usable, bool)
    with np.errstate(divide="ignore"):
        w = np.where(usable, 1.0 / np.asarray(n_shared, np.float64), 0.0)
    # edge b -> a (away from the reference) wherever a can be mapped through b
    _, pred = dijkstra(w.T, directed=True, indices=int(reference), return_predecessors=True)
    paths: list[list[int]] = []
    for a in range(s["C"]):
        if a == reference:
            paths.append([a])
        elif pred[a] < 0:
            paths.append([])
        else:
            path = [a]
            while path[-1] != reference:
                path.append(int(pred[path[-1]]))
            paths.append(path)
    return paths


def linked_cameras(n_shared: np.ndarray, reference: int, min_shared: int) -> np.ndarray:
    """bool (C,): cameras linked to ``reference`` through pairs with ``n_shared[a, b] ≥ min_shared``.

    Examples:
        >>> import numpy as np
        >>> linked_cameras(np.array([[0, 20, 0], [20, 0, 5], [0, 5, 0]]), 0, 12).tolist()
        [True, True, False]
    """
    n = np.asarray(n_shared)
    usable = (n >= min_shared) & ~np.eye(n.shape[0], dtype=bool)
    return np.array([len(p) > 0 for p in camera_paths(usable | usable.T, n, reference)], bool)
