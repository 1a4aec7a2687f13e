"""Gaussian force fields, their threshold regions and their overlap (paper eq. 1–3).

All functions take numpy arrays (or scalars) and broadcast. Distances and
spreads are in metres; field values are dimensionless, in [0, 1].
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def field(p: ArrayLike, centre: ArrayLike, sigma: ArrayLike) -> FloatArray:
    """Eq. 1: the field of an object at ``centre`` with spread ``sigma``, at ``p``."""
    p_a = np.asarray(p, dtype=np.float64)
    k_a = np.asarray(centre, dtype=np.float64)
    s_a = np.asarray(sigma, dtype=np.float64)
    return np.asarray(np.exp(-((k_a - p_a) ** 2) / (2.0 * s_a**2)), dtype=np.float64)


def threshold(sigma: ArrayLike, delta_f: ArrayLike) -> FloatArray:
    """Eq. 2: half-width of the region where the field is at least ``delta_f``.

    The region is ``[k - tau, k + tau]`` with ``tau = sigma * sqrt(2 ln(1/delta_f))``.

    Args:
        sigma: spread, metres, > 0.
        delta_f: force threshold, in (0, 1].

    Returns:
        tau, metres, same broadcast shape as the inputs.
    """
    s_a = np.asarray(sigma, dtype=np.float64)
    d_a = np.asarray(delta_f, dtype=np.float64)
    return np.asarray(s_a * np.sqrt(2.0 * np.log(1.0 / d_a)), dtype=np.float64)


def overlap(
    separation: ArrayLike, sigma_obstacle: ArrayLike, sigma_component: ArrayLike
) -> FloatArray:
    """Eq. 3 in closed form: the largest field value where the two fields are equal.

    Between the two centres the fields cross where ``|p - k| / sk = |c - p| / sc``;
    that crossing is the higher of the two, with value
    ``exp(-d^2 / (2 (sk + sc)^2))`` for a separation ``d = c - k``.

    Args:
        separation: centre-to-centre separation, metres (sign irrelevant).
        sigma_obstacle: the obstacle's spread, metres, > 0.
        sigma_component: the component's spread, metres, > 0.

    Returns:
        The overlap, in (0, 1], broadcast shape of the inputs.
    """
    d_a = np.asarray(separation, dtype=np.float64)
    total = np.asarray(sigma_obstacle, dtype=np.float64) + np.asarray(
        sigma_component, dtype=np.float64
    )
    return np.asarray(np.exp(-(d_a**2) / (2.0 * total**2)), dtype=np.float64)


def range_for_floor(sigma_sum: ArrayLike, floor: ArrayLike) -> FloatArray:
    """Separation beyond which the overlap for ``sk + sc = sigma_sum`` is below ``floor``."""
    return threshold(sigma_sum, floor)
