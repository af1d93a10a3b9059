"""Ray-sphere intersection: the wrist lies on the camera ray and on the sphere of radius FL about
the elbow (paper eq. 4-7). Pure geometry; the decision rules built on it live in the estimator."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

__all__ = [
    "RaySphere",
    "ray_sphere",
    "choose_candidate",
    "ray_point_covariance",
    "ray_point_jacobian",
    "MISS",
    "TANGENT",
    "TWO_POINTS",
]

MISS, TANGENT, TWO_POINTS = 0, 1, 2


class RaySphere(NamedTuple):
    """Intersection of the ray ``o + λ d`` (|d| = 1) with the sphere ``|X - c| = r``.

    ``count`` is ``MISS`` (0), ``TANGENT`` (1) or ``TWO_POINTS`` (2); ``distance`` is the distance L
    from the centre to the ray line (m); ``closest`` the ray point nearest the centre; ``near`` and
    ``far`` the intersections with the smaller and larger λ (both equal ``closest`` unless there are
    two; with a miss they are the closest point too). ``lam_near``, ``lam_far`` their ray parameters.
    """

    count: Int[Array, ...]
    distance: Float[Array, ...]
    closest: Float[Array, "... 3"]
    near: Float[Array, "... 3"]
    far: Float[Array, "... 3"]
    lam_near: Float[Array, ...]
    lam_far: Float[Array, ...]


def ray_sphere(
    origin: Float[ArrayLike, "... 3"],
    direction: Float[ArrayLike, "... 3"],
    center: Float[ArrayLike, "... 3"],
    radius: Float[ArrayLike, ...],
    tangent_tol: float = 1e-9,
) -> RaySphere:
    """Intersect rays with spheres (batched). ``tangent_tol`` (m): |L - r| below it is a tangent."""
    direction = jnp.asarray(direction)
    origin = jnp.asarray(origin, dtype=direction.dtype)
    center = jnp.asarray(center, dtype=direction.dtype)
    radius = jnp.asarray(radius, dtype=direction.dtype)
    lam_c = jnp.sum((center - origin) * direction, axis=-1)
    closest = origin + lam_c[..., None] * direction
    L = jnp.linalg.norm(center - closest, axis=-1)
    h_sq = radius * radius - L * L
    count = jnp.where(
        L > radius + tangent_tol, MISS, jnp.where(L >= radius - tangent_tol, TANGENT, TWO_POINTS)
    )
    two = count == TWO_POINTS
    h = jnp.sqrt(jnp.where(two, h_sq, 1.0)) * two  # safe sqrt: zero half-chord unless two points
    lam_near, lam_far = lam_c - h, lam_c + h
    near = origin + lam_near[..., None] * direction
    far = origin + lam_far[..., None] * direction
    return RaySphere(count, L, closest, near, far, lam_near, lam_far)


def ray_point_jacobian(
    point: Float[ArrayLike, "... 3"],
    center: Float[ArrayLike, "... 3"],
    camera_center: Float[ArrayLike, 3],
    cos_floor: float = 0.2,
) -> Float[Array, "... 3 3"]:
    """How a point that lies where a camera ray meets a sphere moves with the sphere's centre (first
    order, ``(..., 3, 3)``): a shift δ of the centre moves it along the ray (the camera holds it
    across) by ``n·δ / n·d``, with n the sphere's normal at the point and d the ray's direction, so
    ``J = d nᵀ / (n·d)``; ``|n·d|`` is floored at ``cos_floor`` where the ray grazes the sphere (there
    the first-order motion is unbounded; 0.2: at most 5x the centre's)."""
    point = jnp.asarray(point)
    d = point - jnp.asarray(camera_center, point.dtype)
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    n = point - jnp.asarray(center, point.dtype)
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    cos = jnp.sum(n * d, axis=-1)
    cos = jnp.where(cos < 0, -1.0, 1.0) * jnp.maximum(jnp.abs(cos), cos_floor)
    return d[..., :, None] * n[..., None, :] / cos[..., None, None]


def ray_point_covariance(
    point: Float[ArrayLike, "... 3"],
    center: Float[ArrayLike, "... 3"],
    camera_center: Float[ArrayLike, 3],
    center_variance: Float[ArrayLike, ""],
    own_variance: Float[ArrayLike, ""] = 0.0,
    cos_floor: float = 0.2,
) -> Float[Array, "... 3 3"]:
    """The covariance (m², ``(..., 3, 3)``) of a point that lies where a camera ray meets a sphere,
    when the sphere's centre is uncertain by ``center_variance`` (m², per axis) and the point by
    ``own_variance`` (m², per axis) of its own: ``center_variance J Jᵀ`` with
    :func:`ray_point_jacobian`'s J (all of it along the ray, ``1 / (n·d)²`` times the centre's),
    plus the point's own on every axis."""
    point = jnp.asarray(point)
    J = ray_point_jacobian(point, center, camera_center, cos_floor)
    along = jnp.asarray(center_variance, point.dtype) * (J @ jnp.swapaxes(J, -1, -2))
    return along + jnp.asarray(own_variance, point.dtype) * jnp.eye(3, dtype=point.dtype)


def choose_candidate(prev, has_prev, near, far, ok_near, ok_far, arc_near, arc_far):
    """The paper's two-candidate rule (section 4.4, 3a and 3b) for one frame.

    ``ok_*``: the candidate lies on the elbow-flexion arc (and in front of the camera); ``arc_*``:
    its distance to the arc (m). Both on the arc: the one nearer ``prev`` (motion smoothness), or
    without a previous wrist the one nearer the arc; one on the arc: that one; neither: the one
    nearer the arc.
    """
    closer_to_prev = jnp.linalg.norm(near - prev) <= jnp.linalg.norm(far - prev)
    closer_to_arc = arc_near <= arc_far
    pick_near = jnp.where(
        ok_near & ok_far,
        jnp.where(has_prev, closer_to_prev, closer_to_arc),
        jnp.where(ok_near | ok_far, ok_near, closer_to_arc),
    )
    return jnp.where(pick_near, near, far)
