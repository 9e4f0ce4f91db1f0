"""MuJoCo C's contact frame for capsules on a plane, for MJX.

Under a pyramidal friction cone (the default, and what every Gym task uses) the friction pyramid's
edges lie along the contact frame's two tangent axes, so the frame's orientation changes the
dynamics. MuJoCo C (``mjc_PlaneCapsule``) aligns the first tangent with the capsule's axis projected
onto the plane whenever that projection is not degenerate. MJX 3.17 does so only while the
projection is at least 0.5 long (the capsule less than 60 degrees from the plane) and otherwise
falls back to a fixed axis, so a steep capsule touching the floor (an ant's or a humanoid's lower
leg) gets a rotated pyramid: measured on Gym's ant, MJX and MuJoCo C then part by 0.09 in a joint
velocity at the first touch-down. ``c_contact_frames()`` swaps in a plane-capsule collider with
MuJoCo C's frame while an env's physics is traced; nothing outside that ``with`` block changes.
"""

from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp

with contextlib.redirect_stdout(io.StringIO()):  # mjx prints "Failed to import warp" without a GPU
    from mujoco.mjx._src import collision_driver, collision_primitive, math as mjx_math
    from mujoco.mjx._src.types import GeomType

MJ_MINVAL = 1e-15  # MuJoCo's mjMINVAL: below this a projected axis counts as degenerate

_PLANE_CAPSULE = (GeomType.PLANE, GeomType.CAPSULE)


@collision_primitive.collider(ncon=2)
def plane_capsule(plane, cap):
    """Two contacts (the capsule's end spheres against the plane), each with MuJoCo C's frame:
    normal = the plane's z axis, first tangent = the capsule axis projected onto the plane."""
    normal, axis = plane.mat[:, 2], cap.mat[:, 2]
    tangent, length = mjx_math.normalize_with_norm(axis - normal * jnp.dot(normal, axis))
    # degenerate (capsule along the normal): mju_normalize3's fallback, the x axis
    tangent = jnp.where(length < MJ_MINVAL, jnp.array([1.0, 0.0, 0.0]), tangent)
    frame = jnp.stack([normal, tangent, jnp.cross(normal, tangent)])[None]  # [1, 3, 3]
    segment = axis * cap.size[1]
    contacts = []
    for end in (segment, -segment):
        dist, pos = collision_primitive._plane_sphere(normal, plane.pos, cap.pos + end, cap.size[0])
        contacts.append((dist[None], pos[None], frame))
    return jax.tree.map(lambda *x: jnp.concatenate(x), *contacts)


@contextlib.contextmanager
def c_contact_frames():
    """Trace MJX collisions with MuJoCo C's plane-capsule contact frames inside this block."""
    table = collision_driver._COLLISION_FUNC
    original = table[_PLANE_CAPSULE]
    table[_PLANE_CAPSULE] = plane_capsule
    try:
        yield
    finally:
        table[_PLANE_CAPSULE] = original
