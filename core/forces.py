"""Forces on the arm's components and the force sent to the operator (paper eq. 4–6).

This follows ``docs/MODEL.md`` sections 4–5: eq. 3's overlap shape with
per-axis spreads, its magnitude taken along the true separation, its direction
from the contact normal, so that the force is continuous in 3-D and points
away from the obstacle. The static baseline and the dynamic method differ only
in the component spreads passed in.

Shapes: C components, K obstacles, P nearby (component, obstacle) pairs.
Frames: every vector here is in the arm's base frame unless its name says
otherwise. Forces before :func:`to_device` are dimensionless overlaps.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from core.geometry import Proximity

FloatArray = NDArray[np.float64]


def axis_distances(
    prox: Proximity, tau_obstacle_m: FloatArray, n_components: int, d_max_m: float
) -> FloatArray:
    """Per-axis distance from each component to the nearest obstacle field (fuzzy input).

    The paper defines the axis component of the distance vector as "the distance
    from the manipulator to the closest obstacle in that axis". This takes it
    as the distance the component would travel *along axis i* to reach an
    obstacle's field: with the gap to the field ``g = max(0, dist - tau_k)``
    and the unit normal ``n`` from the obstacle to the component, moving along
    axis i closes the gap at the rate ``|n_i|``, so

        ``d_i = min_k g_k / |n_{k,i}|``, capped at ``d_max_m``.

    When the separation lies along one axis, that axis gets ``g`` and the others
    "nothing near", and the value is continuous as ``n_i`` turns towards zero.
    (The component-wise ``max(0, |s_i| - tau)`` reads zero in every axis the
    separation does not involve, so a wall beside the arm would pin the spread
    ahead of it to "very low"; see docs/MODEL.md section 9.)

    Args:
        prox: nearby pairs from :meth:`core.geometry.CollisionWorld.query`.
        tau_obstacle_m: (K,) threshold half-width of each obstacle's field, metres.
        n_components: C.
        d_max_m: the value for "nothing near", metres (the distance universe's top).

    Returns:
        (C, 3) distances, metres, in ``[0, d_max_m]``.
    """
    out = np.full((n_components, 3), d_max_m, dtype=np.float64)
    if len(prox) == 0:
        return out
    gap = np.maximum(prox.signed_distance_m - tau_obstacle_m[prox.obstacle], 0.0)
    rate = np.abs(prox.normal)
    # gap / rate without dividing by zero: a zero rate means "never along this axis".
    along = np.full(rate.shape, d_max_m, dtype=np.float64)
    np.divide(gap[:, None], rate, out=along, where=rate * d_max_m > gap[:, None])
    np.minimum.at(out, prox.component, along)
    return out


def pair_forces(
    prox: Proximity,
    sigma_obstacle_m: FloatArray,
    sigma_component_m: FloatArray,
    floor: float,
) -> FloatArray:
    """Eq. 4 for every nearby pair: the force of obstacle k on component c, per axis.

    ``F_i = n_i * exp(-dist^2 / (2 (sigma_k + sigma_{c,i})^2))`` with
    ``dist = max(signed distance, 0)``: on contact or penetration the overlap
    is at its maximum, 1 (the separation's length would shrink again as the
    shapes interpenetrate, which would weaken the push exactly when it matters).
    Pairs whose overlap is below ``floor`` contribute nothing.

    Args:
        prox: P nearby pairs.
        sigma_obstacle_m: (K,) static spread of each obstacle, metres.
        sigma_component_m: (C, 3) spread of each component per axis, metres.
        floor: overlap below which a pair is ignored, in [0, 1).

    Returns:
        (P, 3) per-pair forces, dimensionless, each axis in [-1, 1].
    """
    if len(prox) == 0:
        return np.zeros((0, 3), dtype=np.float64)
    sigma_sum = sigma_obstacle_m[prox.obstacle][:, None] + sigma_component_m[prox.component]
    dist = np.maximum(prox.signed_distance_m, 0.0)[:, None]
    magnitude = np.exp(-(dist * dist) / (2.0 * sigma_sum * sigma_sum))
    magnitude[magnitude < floor] = 0.0
    return np.asarray(prox.normal * magnitude, dtype=np.float64)


def component_forces(
    prox: Proximity,
    sigma_obstacle_m: FloatArray,
    sigma_component_m: FloatArray,
    floor: float,
) -> FloatArray:
    """Eq. 5: the force on each component, summed over obstacles.

    Returns:
        (C, 3) forces, dimensionless; C is ``sigma_component_m.shape[0]``.
    """
    out = np.zeros((sigma_component_m.shape[0], 3), dtype=np.float64)
    if len(prox) == 0:
        return out
    np.add.at(out, prox.component, pair_forces(prox, sigma_obstacle_m, sigma_component_m, floor))
    return out


def speed_weights(velocity_mps: FloatArray, eps_mps: float) -> FloatArray:
    """Eq. 6's weights, proportional to speed and normalised per axis.

    ``w_{c,i} = (|v_{c,i}| + eps) / sum_c (|v_{c,i}| + eps)``; the floor ``eps``
    keeps a still arm from going numb (then every component weighs the same).

    Args:
        velocity_mps: (C, 3) component velocities, metres/second.
        eps_mps: weight floor, metres/second, > 0.

    Returns:
        (C, 3) weights; each column sums to 1.
    """
    raw = np.abs(velocity_mps) + eps_mps
    return np.asarray(raw / raw.sum(axis=0, keepdims=True), dtype=np.float64)


def aggregate(
    component_force: FloatArray, velocity_mps: FloatArray, eps_mps: float, gain: float
) -> FloatArray:
    """Eq. 6: the force for the operator, per axis, in the base frame.

    Args:
        component_force: (C, 3) from :func:`component_forces`.
        velocity_mps: (C, 3) component velocities, metres/second.
        eps_mps: weight floor, metres/second.
        gain: dimensionless scale applied to the weighted sum.

    Returns:
        (3,) force, dimensionless (newtons after :func:`to_device`).
    """
    w = speed_weights(velocity_mps, eps_mps)
    return np.asarray(gain * (w * component_force).sum(axis=0), dtype=np.float64)


def clamp_norm(force_n: FloatArray, limit_n: float) -> FloatArray:
    """Scale ``force_n`` down to length ``limit_n`` if longer; non-finite input gives zero."""
    if not np.all(np.isfinite(force_n)):
        return np.zeros_like(force_n)
    norm = float(np.linalg.norm(force_n))
    if norm > limit_n > 0.0:
        return np.asarray(force_n * (limit_n / norm), dtype=np.float64)
    if limit_n <= 0.0:
        return np.zeros_like(force_n)
    return force_n


def to_device(
    force_in_base: FloatArray, device2base: FloatArray, newtons_per_unit: float, limit_n: float
) -> FloatArray:
    """Map the operator force into the device frame, scale to newtons, clamp its length.

    Args:
        force_in_base: (3,) dimensionless force in the base frame.
        device2base: (3, 3) rotation to the base frame from the device frame.
        newtons_per_unit: newtons for a force of 1.
        limit_n: the device's force limit, newtons (the Falcon: 8 by default).

    Returns:
        (3,) force in the device frame, newtons, with length at most ``limit_n``;
        zero if anything was not finite.
    """
    force_in_device = device2base.T @ force_in_base * newtons_per_unit
    return clamp_norm(np.asarray(force_in_device, dtype=np.float64), limit_n)
