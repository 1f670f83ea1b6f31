"""Vectorized planar scoring of paths for the bottle-passing tasks (paper IV.C).

A path is an array of shape ``(..., T, 2)``: ``T`` planar positions (metres) of the held bottle
or end effector, joined by straight segments. Every function works on any batch shape ``...``
at once (no Python loop over the batch) and is shared by the planar and the UR10 task.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "BOTTLE_PENALTY",
    "CROSS_PENALTY",
    "LENGTH_PENALTY",
    "bottle_reward",
    "bottle_reward_terms",
    "discs_hit",
    "gap_crossings",
    "gate_crossings",
    "min_distances",
    "path_length",
]

BOTTLE_PENALTY = 2.0
"""Reward lost per bottle knocked down (paper eq. 4)."""
CROSS_PENALTY = 4.0
"""Reward lost when the path does not pass between the bottles (paper eq. 4)."""
LENGTH_PENALTY = 0.15
"""Reward lost per metre of path (paper eq. 4)."""


def _as_paths(paths: ArrayLike) -> np.ndarray:
    p = np.asarray(paths, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 2 or p.shape[-2] < 1:
        raise ValueError(f"paths must have shape (..., T, 2) with T >= 1, got {p.shape}")
    return p


def _as_centres(centres: ArrayLike, n: int | None = None) -> np.ndarray:
    c = np.asarray(centres, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2 or (n is not None and c.shape[0] != n):
        want = "(n, 2)" if n is None else f"({n}, 2)"
        raise ValueError(f"centres must have shape {want}, got {c.shape}")
    return c


def _segments(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segment starts and end-minus-start, each (..., S, 2); a 1-point path is one 0-length one."""
    if p.shape[-2] == 1:
        return p, np.zeros_like(p)
    return p[..., :-1, :], np.diff(p, axis=-2)


def min_distances(paths: ArrayLike, centres: ArrayLike) -> np.ndarray:
    """Smallest distance (m) from each path to each centre, over the segments: shape (..., n).

    Args:
        paths: shape (..., T, 2).
        centres: shape (n, 2).
    """
    p, c = _as_paths(paths), _as_centres(centres)
    a, d = _segments(p)
    rel = c[:, None, :] - a[..., None, :, :]  # (..., n, S, 2): centre relative to segment start
    len2 = np.einsum("...si,...si->...s", d, d)[..., None, :]  # (..., 1, S)
    dot = np.einsum("...nsi,...si->...ns", rel, d)
    s = np.clip(np.divide(dot, len2, out=np.zeros_like(dot), where=len2 > 0), 0.0, 1.0)
    closest = rel - s[..., None] * d[..., None, :, :]
    return np.sqrt(np.einsum("...i,...i->...", closest, closest)).min(axis=-1)


def discs_hit(paths: ArrayLike, centres: ArrayLike, radius: float) -> np.ndarray:
    """Whether each path touches each disc (distance <= radius), checking whole segments.

    A path that steps over a disc between two samples still hits it.

    Args:
        paths: shape (..., T, 2), metres.
        centres: disc centres, shape (n, 2), metres.
        radius: collision radius (m), > 0.

    Returns:
        bool array, shape (..., n).
    """
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius!r}")
    return min_distances(paths, centres) <= radius


def gap_crossings(paths: ArrayLike, centres: ArrayLike, radius: float) -> np.ndarray:
    """How many times each path crosses the gap between two discs.

    The gap is the part of the segment joining the two centres that lies outside both discs.
    A vertex exactly on the gap's line counts on one side only (half-open sides), so a path
    that passes through the gap at a sample point counts once and one that only touches it
    counts an even number of times.

    Args:
        paths: shape (..., T, 2), metres.
        centres: the two disc centres, shape (2, 2), metres, farther apart than ``2 * radius``.
        radius: collision radius (m), > 0.

    Returns:
        int array, shape (...): the number of crossings (odd: passed between the discs).
    """
    p, c = _as_paths(paths), _as_centres(centres, n=2)
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius!r}")
    axis = c[1] - c[0]
    dist = float(np.hypot(*axis))
    if not dist > 2 * radius:
        raise ValueError(
            f"the discs overlap: centre distance {dist:.4g} m <= 2 * radius {2 * radius:.4g} m"
        )
    u = axis / dist
    a, b = c[0] + radius * u, c[1] - radius * u  # gap end points on the disc boundaries
    g = b - a
    rel = p - a
    side = g[0] * rel[..., 1] - g[1] * rel[..., 0]  # (..., T): cross(g, p - a)
    positive = side > 0
    change = positive[..., :-1] != positive[..., 1:]  # (..., T - 1)
    s0, s1 = side[..., :-1], side[..., 1:]
    denom = s0 - s1  # non-zero wherever the side changes
    frac = np.divide(s0, denom, out=np.zeros_like(s0), where=change)
    hit = p[..., :-1, :] + frac[..., None] * np.diff(p, axis=-2)  # on the gap's line
    along = np.einsum("...i,i->...", hit - a, g) / float(g @ g)
    inside = change & (along >= 0.0) & (along <= 1.0)
    return np.count_nonzero(inside, axis=-1)


def gate_crossings(paths: ArrayLike, gate: ArrayLike, radius: float) -> np.ndarray:
    """How many times each path passes through a gate: a row of discs and the gaps between them.

    ``gate`` lists ``k >= 2`` disc centres in order along the row; the gaps are those between
    consecutive discs (as in :func:`gap_crossings`), and the count is their sum. A path that goes
    round the row's ends crosses no gap; one that passes a gap and comes back through another
    counts two. An odd count: the path ended on the other side of the gate.

    Args:
        paths: shape (..., T, 2), metres.
        gate: disc centres, shape (k, 2), metres; consecutive ones farther apart than
            ``2 * radius``.
        radius: collision radius (m), > 0.

    Returns:
        int array, shape (...).

    >>> gate = [(0.0, 0.0), (0.2, 0.0), (0.4, 0.0)]
    >>> int(gate_crossings([[0.1, -1.0], [0.1, 1.0], [0.3, 1.0], [0.3, -1.0]], gate, 0.05))
    2
    """
    c = _as_centres(gate)
    if c.shape[0] < 2:
        raise ValueError(f"a gate needs at least two discs, got shape {c.shape}")
    return sum(
        (gap_crossings(paths, c[i : i + 2], radius) for i in range(c.shape[0] - 1)),
        start=np.zeros(np.shape(paths)[:-2], dtype=np.intp),
    )


def path_length(paths: ArrayLike) -> np.ndarray:
    """Length (m) of each path, shape (...), for paths of shape (..., T, 2)."""
    p = _as_paths(paths)
    return np.sqrt(np.square(np.diff(p, axis=-2)).sum(axis=-1)).sum(axis=-1)


def bottle_reward_terms(
    n_down: ArrayLike, crossed: ArrayLike, length: ArrayLike
) -> dict[str, np.ndarray]:
    """The three terms of the bottle reward (paper eq. 4), each broadcast to a common shape.

    Returns:
        ``reward_bottles = -2 * n_down``, ``reward_cross = -4 * (1 - crossed)``,
        ``reward_length = -0.15 * length``.
    """
    n, x, L = np.broadcast_arrays(
        np.asarray(n_down, dtype=np.float64),
        np.asarray(crossed, dtype=np.float64),
        np.asarray(length, dtype=np.float64),
    )
    return {
        "reward_bottles": -BOTTLE_PENALTY * n,
        "reward_cross": -CROSS_PENALTY * (1.0 - x),
        "reward_length": -LENGTH_PENALTY * L,
    }


def bottle_reward(n_down: ArrayLike, crossed: ArrayLike, length: ArrayLike) -> np.ndarray:
    """``R = -2 * n_down - 4 * (1 - crossed) - 0.15 * length`` (paper eq. 4).

    Args:
        n_down: bottles knocked down, shape (...).
        crossed: whether the path passed between the bottles (odd crossings), shape (...).
        length: path length (m), shape (...).

    >>> float(bottle_reward(2, False, 0.8))
    -8.12
    """
    t = bottle_reward_terms(n_down, crossed, length)
    return t["reward_bottles"] + t["reward_cross"] + t["reward_length"]
