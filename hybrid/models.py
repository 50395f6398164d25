"""Planar motion and sensor models shared by every method, with Jacobians.

Conventions
-----------
* A pose is ``world_T_body = (x, y, phi)``: position in metres (or the
  dataset's length unit) and heading in radians, shape ``(..., 3)``.
* An odometry increment ``body_t_next = (dx, dy, dphi)`` is expressed in the
  body frame of the pose it starts from (the ``gtsam.Pose2`` ``between``).
* A range-bearing measurement is ``z = (range, bearing)`` with the bearing in
  the body frame, wrapped to ``(-pi, pi]`` (paper eq. 18).
* All functions broadcast over leading dimensions; Jacobians have shape
  ``(..., rows, cols)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "wrap_angle",
    "compose",
    "compose_jacobians",
    "compose_chain",
    "compose_with_covariance",
    "between",
    "range_bearing",
    "range_bearing_jacobians",
    "inverse_range_bearing",
    "inverse_range_bearing_jacobians",
    "range_only",
    "range_only_jacobians",
]

Array = NDArray[np.float64]


def wrap_angle(a: ArrayLike) -> Array:
    """Wrap angles to ``(-pi, pi]``.

    Parameters
    ----------
    a : array_like
        Angles in radians, any shape.

    Returns
    -------
    ndarray
        Same shape, in ``(-pi, pi]``.
    """
    a = np.asarray(a, dtype=float)
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def compose(world_T_body: ArrayLike, body_t_next: ArrayLike) -> Array:
    """Apply a body-frame odometry increment to a pose.

    Parameters
    ----------
    world_T_body : array_like, shape (..., 3)
        ``world_T_body`` as ``(x, y, phi)``.
    body_t_next : array_like, shape (..., 3)
        ``body_t_next`` as ``(dx, dy, dphi)``.

    Returns
    -------
    ndarray, shape (..., 3)
        ``world_T_next``, heading wrapped to ``(-pi, pi]``.
    """
    pose = np.asarray(world_T_body, dtype=float)
    u = np.asarray(body_t_next, dtype=float)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    out = np.empty(np.broadcast_shapes(pose.shape, u.shape))
    out[..., 0] = pose[..., 0] + c * u[..., 0] - s * u[..., 1]
    out[..., 1] = pose[..., 1] + s * u[..., 0] + c * u[..., 1]
    out[..., 2] = wrap_angle(pose[..., 2] + u[..., 2])
    return out


def compose_jacobians(world_T_body: ArrayLike,
                      body_t_next: ArrayLike) -> tuple[Array, Array, Array]:
    """Compose and return the Jacobians with respect to the pose and the increment.

    Returns
    -------
    new_pose : ndarray, shape (..., 3)
    J_pose : ndarray, shape (..., 3, 3)
        ``d new_pose / d pose``.
    J_u : ndarray, shape (..., 3, 3)
        ``d new_pose / d u``.
    """
    pose = np.asarray(world_T_body, dtype=float)
    u = np.asarray(body_t_next, dtype=float)
    new = compose(pose, u)
    shape = new.shape[:-1]
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    dx, dy = u[..., 0], u[..., 1]
    if pose.shape != u.shape:  # a batch of one against the other
        c, s = np.broadcast_to(c, shape), np.broadcast_to(s, shape)
        dx, dy = np.broadcast_to(dx, shape), np.broadcast_to(dy, shape)
    J_x = np.zeros(shape + (3, 3))
    J_x[..., 0, 0] = 1.0
    J_x[..., 1, 1] = 1.0
    J_x[..., 2, 2] = 1.0
    J_x[..., 0, 2] = -s * dx - c * dy
    J_x[..., 1, 2] = c * dx - s * dy
    J_u = np.zeros(shape + (3, 3))
    J_u[..., 0, 0] = c
    J_u[..., 0, 1] = -s
    J_u[..., 1, 0] = s
    J_u[..., 1, 1] = c
    J_u[..., 2, 2] = 1.0
    return new, J_x, J_u


def compose_chain(world_T_start: ArrayLike, body_t_next: ArrayLike) -> Array:
    """Dead reckoning: ``x_0 = start``, ``x_{t+1} = x_t (+) u_t`` (eq. 17's chain), vectorised.

    ``phi_t = phi_0 + sum_{s<t} dphi_s`` and ``p_{t+1} = p_t + R(phi_t) (dx_t, dy_t)``,
    the positions accumulated in order, so each position is the one
    :func:`compose` applied step by step gives (up to the heading wrap inside the
    rotation, which the trigonometric functions ignore).

    Parameters
    ----------
    world_T_start : array_like, shape (3,)
        The first pose ``(x, y, phi)``.
    body_t_next : array_like, shape (T, 3)
        Increments ``(dx, dy, dphi)``, each in the body frame of the pose it starts from.

    Returns
    -------
    ndarray, shape (T + 1, 3)
        ``world_T_body`` of poses ``0..T``, headings wrapped to ``(-pi, pi]``.
    """
    start = np.asarray(world_T_start, dtype=float)
    inc = np.asarray(body_t_next, dtype=float).reshape(-1, 3)
    T = inc.shape[0]
    phi = np.empty(T + 1)
    phi[0] = start[2]
    np.cumsum(inc[:, 2], out=phi[1:])
    phi[1:] += start[2]
    c, s = np.cos(phi[:-1]), np.sin(phi[:-1])
    out = np.empty((T + 1, 3))
    out[0, :2] = start[:2]
    out[1:, 0] = c * inc[:, 0] - s * inc[:, 1]
    out[1:, 1] = s * inc[:, 0] + c * inc[:, 1]
    out[:, 0] = np.cumsum(out[:, 0])
    out[:, 1] = np.cumsum(out[:, 1])
    out[:, 2] = wrap_angle(phi)
    return out


def compose_with_covariance(world_T_body: ArrayLike, cov: ArrayLike, body_t_next: ArrayLike,
                            odometry_cov: ArrayLike) -> tuple[Array, Array]:
    """One dead-reckoning step with first-order covariance propagation.

    ``x' = x (+) u`` and ``P' = J_x P J_x^T + J_u Q J_u^T`` (:func:`compose_jacobians`),
    symmetrised.

    Parameters
    ----------
    world_T_body : array_like, shape (3,)
    cov : array_like, shape (3, 3)
        Covariance of ``world_T_body``.
    body_t_next : array_like, shape (3,)
    odometry_cov : array_like, shape (3, 3)
        Covariance ``Q`` of ``body_t_next``.

    Returns
    -------
    world_T_next : ndarray, shape (3,)
    cov_next : ndarray, shape (3, 3)
    """
    new, J_x, J_u = compose_jacobians(world_T_body, body_t_next)
    P = J_x @ np.asarray(cov, dtype=float) @ J_x.T + J_u @ np.asarray(odometry_cov) @ J_u.T
    return new, 0.5 * (P + P.T)


def between(world_T_a: ArrayLike, world_T_b: ArrayLike) -> Array:
    """Body-frame increment ``u`` with ``compose(world_T_a, u) == world_T_b``.

    Parameters
    ----------
    world_T_a, world_T_b : array_like, shape (..., 3)

    Returns
    -------
    ndarray, shape (..., 3)
        ``(dx, dy, dphi)`` in the frame of ``world_T_a``, ``dphi`` wrapped.
    """
    a = np.asarray(world_T_a, dtype=float)
    b = np.asarray(world_T_b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    ddx = b[..., 0] - a[..., 0]
    ddy = b[..., 1] - a[..., 1]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = c * ddx + s * ddy
    out[..., 1] = -s * ddx + c * ddy
    out[..., 2] = wrap_angle(b[..., 2] - a[..., 2])
    return out


def _offset(pose: Array, landmark: Array) -> tuple[Array, Array, Array]:
    dx = landmark[..., 0] - pose[..., 0]
    dy = landmark[..., 1] - pose[..., 1]
    q = dx * dx + dy * dy
    if (q <= 0.0).any():
        raise ValueError("landmark coincides with the sensor position: range is zero, "
                         "bearing and Jacobians are undefined")
    return dx, dy, q


def range_bearing(world_T_body: ArrayLike, world_t_landmark: ArrayLike) -> Array:
    """Range and bearing of a landmark seen from a pose (paper eq. 18, noise-free).

    Parameters
    ----------
    world_T_body : array_like, shape (..., 3)
    world_t_landmark : array_like, shape (..., 2)
        World position of the landmark.

    Returns
    -------
    ndarray, shape (..., 2)
        ``(range, bearing)``; bearing in the body frame, in ``(-pi, pi]``.
    """
    pose = np.asarray(world_T_body, dtype=float)
    landmark = np.asarray(world_t_landmark, dtype=float)
    dx, dy, q = _offset(pose, landmark)
    out = np.empty(np.broadcast_shapes(pose.shape[:-1], landmark.shape[:-1]) + (2,))
    out[..., 0] = np.sqrt(q)
    out[..., 1] = wrap_angle(np.arctan2(dy, dx) - pose[..., 2])
    return out


def range_bearing_jacobians(world_T_body: ArrayLike,
                            world_t_landmark: ArrayLike) -> tuple[Array, Array, Array]:
    """Range-bearing measurement with Jacobians.

    Returns
    -------
    z : ndarray, shape (..., 2)
    H_pose : ndarray, shape (..., 2, 3)
        ``dz / d pose``.
    H_landmark : ndarray, shape (..., 2, 2)
        ``dz / d landmark``.
    """
    pose = np.asarray(world_T_body, dtype=float)
    landmark = np.asarray(world_t_landmark, dtype=float)
    dx, dy, q = _offset(pose, landmark)
    r = np.sqrt(q)
    shape = r.shape
    z = np.empty(shape + (2,))
    z[..., 0] = r
    z[..., 1] = wrap_angle(np.arctan2(dy, dx) - pose[..., 2])
    H_l = np.empty(shape + (2, 2))
    H_l[..., 0, 0] = dx / r
    H_l[..., 0, 1] = dy / r
    H_l[..., 1, 0] = -dy / q
    H_l[..., 1, 1] = dx / q
    H_x = np.zeros(shape + (2, 3))
    H_x[..., :, :2] = -H_l
    H_x[..., 1, 2] = -1.0
    return z, H_x, H_l


def inverse_range_bearing(world_T_body: ArrayLike, z: ArrayLike) -> Array:
    """Landmark position from a pose and a range-bearing measurement.

    Parameters
    ----------
    world_T_body : array_like, shape (..., 3)
    z : array_like, shape (..., 2)
        ``(range, bearing)``.

    Returns
    -------
    ndarray, shape (..., 2)
        ``world_t_landmark = (x, y) + range * (cos(bearing + phi), sin(bearing + phi))``.
    """
    pose = np.asarray(world_T_body, dtype=float)
    z = np.asarray(z, dtype=float)
    a = z[..., 1] + pose[..., 2]
    out = np.empty(np.broadcast_shapes(pose.shape[:-1], z.shape[:-1]) + (2,))
    out[..., 0] = pose[..., 0] + z[..., 0] * np.cos(a)
    out[..., 1] = pose[..., 1] + z[..., 0] * np.sin(a)
    return out


def inverse_range_bearing_jacobians(world_T_body: ArrayLike,
                                    z: ArrayLike) -> tuple[Array, Array, Array]:
    """Inverse observation with Jacobians.

    Returns
    -------
    landmark : ndarray, shape (..., 2)
    G_pose : ndarray, shape (..., 2, 3)
        ``d landmark / d pose``.
    G_z : ndarray, shape (..., 2, 2)
        ``d landmark / d z``.
    """
    pose = np.asarray(world_T_body, dtype=float)
    z = np.asarray(z, dtype=float)
    lm = inverse_range_bearing(pose, z)
    shape = lm.shape[:-1]
    a = np.broadcast_to(z[..., 1] + pose[..., 2], shape)
    r = np.broadcast_to(z[..., 0], shape)
    c, s = np.cos(a), np.sin(a)
    G_x = np.zeros(shape + (2, 3))
    G_x[..., 0, 0] = 1.0
    G_x[..., 1, 1] = 1.0
    G_x[..., 0, 2] = -r * s
    G_x[..., 1, 2] = r * c
    G_z = np.empty(shape + (2, 2))
    G_z[..., 0, 0] = c
    G_z[..., 0, 1] = -r * s
    G_z[..., 1, 0] = s
    G_z[..., 1, 1] = r * c
    return lm, G_x, G_z


def range_only(world_T_body: ArrayLike, world_t_landmark: ArrayLike) -> Array:
    """Range from the pose's position to a landmark.

    Returns
    -------
    ndarray, shape (..., 1)
    """
    pose = np.asarray(world_T_body, dtype=float)
    landmark = np.asarray(world_t_landmark, dtype=float)
    _, _, q = _offset(pose, landmark)
    return np.sqrt(q)[..., None]


def range_only_jacobians(world_T_body: ArrayLike,
                         world_t_landmark: ArrayLike) -> tuple[Array, Array, Array]:
    """Range measurement with Jacobians.

    Returns
    -------
    z : ndarray, shape (..., 1)
    H_pose : ndarray, shape (..., 1, 3)
    H_landmark : ndarray, shape (..., 1, 2)
    """
    pose = np.asarray(world_T_body, dtype=float)
    landmark = np.asarray(world_t_landmark, dtype=float)
    dx, dy, q = _offset(pose, landmark)
    r = np.sqrt(q)
    H_l = np.empty(r.shape + (1, 2))
    H_l[..., 0, 0] = dx / r
    H_l[..., 0, 1] = dy / r
    H_x = np.zeros(r.shape + (1, 3))
    H_x[..., 0, :2] = -H_l[..., 0, :]
    return r[..., None], H_x, H_l
