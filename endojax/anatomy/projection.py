"""The C-arm image plane: 3D anatomy frame -> 2D fluoroscopy coordinates, and back.

Anatomy frame (mm): x towards the patient's left, y cranial (up), z from anterior to
posterior (away from the X-ray source in the default view). The default C-arm (both angles 0)
is a posterior-anterior view whose image plane is the x-y plane, so image coordinates are
(x, y) and z is depth. The projection is orthographic (parallel beam): at a typical source-
to-image distance of ~1 m the magnification varies by a few percent across an arch.

`lao_rad` turns the C-arm about the cranial (y) axis (positive: left anterior oblique),
`cran_rad` about the lateral (x) axis (positive: cranial tilt).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class CArm:
    """C-arm orientation in radians (see module docstring for the convention)."""

    lao_rad: float = 0.0
    cran_rad: float = 0.0

    def rotation(self) -> jax.Array:
        return rotation(self.lao_rad, self.cran_rad)


def rotation(lao_rad: jax.Array | float, cran_rad: jax.Array | float) -> jax.Array:
    """(3, 3) rotation from the anatomy frame to the image frame (u, v, depth).

    Traceable, so per-environment C-arm angles can be randomised under vmap.
    """
    ca, sa = jnp.cos(lao_rad), jnp.sin(lao_rad)
    cc, sc = jnp.cos(cran_rad), jnp.sin(cran_rad)
    ry = jnp.array([[ca, 0.0, -sa], [0.0, 1.0, 0.0], [sa, 0.0, ca]])
    rx = jnp.array([[1.0, 0.0, 0.0], [0.0, cc, -sc], [0.0, sc, cc]])
    return rx @ ry


def project(p_mm: jax.Array, rot: jax.Array) -> jax.Array:
    """Image-plane coordinates (..., 2) in mm of points p_mm (..., 3)."""
    return (p_mm @ rot.T)[..., :2]


def depth(p_mm: jax.Array, rot: jax.Array) -> jax.Array:
    """Depth along the beam (...,) in mm of points p_mm (..., 3)."""
    return (p_mm @ rot.T)[..., 2]


def unproject(uv_mm: jax.Array, depth_mm: jax.Array, rot: jax.Array) -> jax.Array:
    """Inverse of (project, depth): (..., 2) and (...,) -> (..., 3) anatomy-frame points."""
    q = jnp.concatenate([uv_mm, depth_mm[..., None]], axis=-1)
    return q @ rot


def heading(direction: jax.Array, rot: jax.Array) -> jax.Array:
    """Image-plane heading angle (...,) in rad of 3D directions (..., 3): atan2(dv, du)."""
    d = project(direction, rot)
    return jnp.arctan2(d[..., 1], d[..., 0])


def heading_gain(direction: jax.Array, axis: jax.Array, rot: jax.Array) -> jax.Array:
    """d heading / d phi (...,): how fast the image-plane heading of ``direction`` (..., 3) turns when
    it rotates by phi about ``axis`` (..., 3) (right-handed; both need not be unit vectors).

    For a J-tip wire, ``direction`` is the tip's and ``axis`` the wire's just proximal to the J: the
    wire's rotation turns the projected tip heading by this many rad per rad (the kinematic model's
    heading gain, :mod:`~endojax.control.kinematic`). Closed form: with p = P d and q = P (a x d),
    d/dphi atan2(p_v, p_u) = (p_u q_v - p_v q_u) / |p|^2; 0 where the direction points along the beam.
    """
    a = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    p = project(direction, rot)
    q = project(jnp.cross(a, direction), rot)
    p2 = jnp.sum(p * p, axis=-1)
    tiny = 1e-12 * jnp.sum(direction * direction, axis=-1)
    return jnp.where(p2 > tiny, (p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]) / jnp.maximum(p2, tiny), 0.0)
