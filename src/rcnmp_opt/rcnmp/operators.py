"""The genetic operators of RC-NMP (paper section III, steps IV and V), as pure functions.

- Crossover (temporal blending in latent space): a child is decoded with the latent of parent A
  up to a cut time and with the latent of parent B after it; the mirror child swaps the parents.
  :func:`crossover_latents` builds the per-time latents; the model decodes them.
- Mutation (task space): smoothed Gaussian noise, i.e. ``n_knots`` Gaussian values interpolated by
  a spline of the given degree to the full horizon, added to each trajectory. The knots are
  independent, or correlated through a ``shape`` factor (an RC-NMP+ option);
  :func:`knot_projection` maps trajectories back to least-squares knot values.

Every function that samples takes an explicit ``numpy.random.Generator``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from scipy.interpolate import make_interp_spline

__all__ = [
    "crossover_latents",
    "draw_cuts",
    "knot_projection",
    "mutate",
    "smooth_noise",
    "spline_matrix",
]


@lru_cache(maxsize=32)
def spline_matrix(horizon: int, n_knots: int, degree: int) -> np.ndarray:
    """Linear map, shape (horizon, n_knots), from knot values to the interpolating spline.

    The knots sit at evenly spaced normalized times; the spline passes through every knot.
    The returned array is read-only (it is cached).
    """
    if n_knots < 2:
        raise ValueError(f"n_knots must be at least 2, got {n_knots}")
    if not 1 <= degree < n_knots:
        raise ValueError(f"degree must be in [1, n_knots - 1] = [1, {n_knots - 1}], got {degree}")
    if horizon < 2:
        raise ValueError(f"horizon must be at least 2, got {horizon}")
    knots_t = np.linspace(0.0, 1.0, n_knots)
    spline = make_interp_spline(knots_t, np.eye(n_knots), k=degree, axis=0)
    m = spline(np.linspace(0.0, 1.0, horizon))
    m.setflags(write=False)
    return m


@lru_cache(maxsize=32)
def knot_projection(horizon: int, n_knots: int, degree: int) -> np.ndarray:
    """Linear map, shape (n_knots, horizon), from a trajectory to the knot values whose spline
    (:func:`spline_matrix`) is nearest to it in least squares. Read-only (cached)."""
    p = np.linalg.pinv(spline_matrix(horizon, n_knots, degree))
    p.setflags(write=False)
    return p


def smooth_noise(
    rng: np.random.Generator,
    n: int,
    horizon: int,
    dim: int,
    sigma: float | np.ndarray,
    *,
    n_knots: int = 20,
    degree: int = 5,
    shape: np.ndarray | None = None,
    draws: np.ndarray | None = None,
) -> np.ndarray:
    """Smoothed Gaussian noise, shape (n, horizon, dim).

    Args:
        rng: random generator.
        n: number of noise trajectories.
        horizon: time points ``T``.
        dim: task-space dimensions ``d``.
        sigma: standard deviation of the knot values: a scalar or one value per trajectory
            (shape (n,)), in the units of the trajectory.
        n_knots: Gaussian knots spread evenly over the horizon (paper: 20).
        degree: spline degree (paper: 5, quintic, for the bottle task; 3 for via points).
        shape: None for independent knots, else a factor ``A`` of shape
            (n_knots * dim, n_knots * dim): the knots, flattened knot-major (knot ``k`` and
            dimension ``j`` at ``k * dim + j``), are ``sigma * A @ eps`` with covariance
            ``sigma**2 * A @ A.T``. Both draw the same standard normals.
        draws: the standard normals (n, n_knots, dim) to use instead of drawing them from
            ``rng`` (drawn as ``rng.standard_normal((n, n_knots, dim))``, they give the same
            noise as leaving them to this function).
    """
    sigma = np.asarray(sigma, dtype=np.float64)
    if np.any(sigma < 0) or not np.all(np.isfinite(sigma)):
        raise ValueError(f"sigma must be finite and non-negative, got {sigma}")
    if sigma.ndim == 1:
        if sigma.shape != (n,):
            raise ValueError(f"sigma must be a scalar or have shape ({n},), got {sigma.shape}")
        sigma = sigma[:, None, None]
    if draws is None:
        eps = rng.standard_normal((n, n_knots, dim))
    elif np.shape(draws) != (n, n_knots, dim):
        raise ValueError(f"draws must have shape {(n, n_knots, dim)}, got {np.shape(draws)}")
    else:
        eps = np.asarray(draws, dtype=np.float64)
    if shape is not None:
        size = n_knots * dim
        if np.shape(shape) != (size, size):
            raise ValueError(f"shape must have shape ({size}, {size}), got {np.shape(shape)}")
        eps = (eps.reshape(n, size) @ np.asarray(shape).T).reshape(n, n_knots, dim)
    knots = eps * sigma
    return np.einsum("tk,nkd->ntd", spline_matrix(horizon, n_knots, degree), knots)


def mutate(
    rng: np.random.Generator,
    trajectories: np.ndarray,
    sigma: float | np.ndarray,
    *,
    n_knots: int = 20,
    degree: int = 5,
) -> np.ndarray:
    """``trajectories`` (n, T, d) plus :func:`smooth_noise` of the same shape."""
    trajectories = np.asarray(trajectories, dtype=np.float64)
    if trajectories.ndim != 3:
        raise ValueError(f"trajectories must have shape (n, T, d), got {trajectories.shape}")
    n, horizon, dim = trajectories.shape
    noise = smooth_noise(rng, n, horizon, dim, sigma, n_knots=n_knots, degree=degree)
    return trajectories + noise


def draw_cuts(rng: np.random.Generator, m: int, low: int, high: int) -> np.ndarray:
    """``m`` cut indices drawn uniformly from ``[low, high)``, shape (m,)."""
    if not 0 < low < high:
        raise ValueError(f"cut range must satisfy 0 < low < high, got [{low}, {high})")
    return rng.integers(low, high, size=m)


def crossover_latents(
    z_a: torch.Tensor, z_b: torch.Tensor, cuts: np.ndarray | torch.Tensor, horizon: int
) -> torch.Tensor:
    """Per-time latents of the two children of each pair, shape (2m, horizon, L).

    Child ``i`` (``i < m``) uses ``z_a[i]`` at time indices ``< cuts[i]`` and ``z_b[i]`` from the
    cut on; child ``m + i`` is its mirror (``z_b[i]`` first, then ``z_a[i]``).

    Args:
        z_a: latents of the first parents, shape (m, L).
        z_b: latents of the second parents, shape (m, L).
        cuts: cut indices in ``[1, horizon - 1]``, shape (m,).
        horizon: number of time points ``T``.
    """
    if z_a.shape != z_b.shape or z_a.ndim != 2:
        raise ValueError(f"z_a and z_b must both have shape (m, L), got {z_a.shape}, {z_b.shape}")
    cuts = torch.as_tensor(np.asarray(cuts), device=z_a.device)
    if cuts.shape != (z_a.shape[0],):
        raise ValueError(f"cuts must have shape ({z_a.shape[0]},), got {tuple(cuts.shape)}")
    before = torch.arange(horizon, device=z_a.device)[None, :] < cuts[:, None]  # (m, T)
    before = before[..., None]
    first = torch.where(before, z_a[:, None, :], z_b[:, None, :])
    mirror = torch.where(before, z_b[:, None, :], z_a[:, None, :])
    return torch.cat([first, mirror], dim=0)
