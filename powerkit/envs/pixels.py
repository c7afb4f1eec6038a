"""Pixel views of physics envs: a side view drawn with OpenCV from the physics state's geometry.

The camera looks along the world y axis at the x–z plane and follows the root body's x;
the ground is world-fixed, with stripes every ``mark_spacing`` metres, so that a still
frame shows where the body stands on it and a stack of frames how fast it moves. The stripes
are drawn at the camera's exact sub-pixel position (each column the share of it that each
stripe covers): at the speeds of slow data the ground moves a fraction of a pixel per step,
and rounded to whole pixels that motion, which is most of HalfCheetah's reward, would not be
in the frames at all. Each body's capsules, spheres and boxes are projected and filled in a
colour of its own.

Headless and host-side, the same on CPU and GPU machines: the geometry (forward kinematics
of the generalized positions ``q``, then each geom's pose) is one jitted JAX function over a
batch; the drawing is OpenCV on uint8 arrays. Rendering from ``q`` rather than from a
backend's own state means any Brax backend, and any stored trajectory of ``q``, draws the
same picture.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from powerkit.envs.params import PixelParams
from powerkit.errors import PowerkitError

# MuJoCo geom type codes (mjtGeom) the side view draws; the plane is the ground.
_PLANE, _SPHERE, _CAPSULE, _CYLINDER, _BOX = 0, 2, 3, 5, 6
_DRAWN = {_SPHERE: "sphere", _CAPSULE: "capsule", _CYLINDER: "cylinder", _BOX: "box"}
_MJ_GEOM_NAMES = {0: "plane", 1: "hfield", 2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder",
                  6: "box", 7: "mesh", 8: "sdf"}

# RGB (OpenCV draws whatever channel order it is given).
_SKY = (214, 226, 236)
# Alternating stripes, contrasted so that a tenth of a pixel of motion changes the stripes'
# edge columns by ~7 of 255.
_GROUND = ((110, 90, 70), (180, 160, 140))
_GROUND_LINE = (60, 50, 40)
_BODY_PALETTE = ((230, 110, 40), (70, 170, 60), (40, 90, 200), (160, 60, 160), (200, 180, 30),
                 (200, 90, 90), (40, 140, 140), (160, 60, 50), (60, 150, 200))
_SUBPIXEL_BITS = 4  # OpenCV's `shift`: coordinates in 1/16 px, so small limbs move smoothly
# Part of a pixel env's describe() (so of the dataset cache key): frames drawn by another
# version of the side view are drawn again, not served from the cache. 2: sub-pixel ground.
SIDE_VIEW_VERSION = 2


def _rotate(quat: jax.Array, vec: jax.Array) -> jax.Array:
    """``vec`` rotated by the unit quaternion ``quat`` (w, x, y, z)."""
    w, u = quat[..., :1], quat[..., 1:]
    t = 2.0 * jnp.cross(u, vec)
    return vec + w * t + jnp.cross(u, t)


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


@dataclass(frozen=True)
class SideView:
    """Draws ``[N, size, size, 3]`` uint8 RGB frames of a Brax system from its generalized
    positions ``q`` ``[N, q_size]``. Build it with ``side_view(sys, params)``."""

    params: PixelParams
    kinds: tuple[int, ...]  # [G] MuJoCo geom type of each drawn geom
    radius_px: tuple[int, ...]  # [G] sphere/capsule end radius, in 1/16 px
    thickness_px: tuple[int, ...]  # [G] capsule/cylinder line thickness, in px
    colors: tuple[tuple[int, int, int], ...]  # [G] RGB
    background: np.ndarray  # [size, size, 3]: the sky and the ground line (stripes: ground_rows)
    period_px: float  # the ground pattern's period (two stripes) in px
    geometry: Any  # jitted q [N, q_size] -> (points [N, G, 8, 2] world x-z, root_x [N])

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self.params.size, self.params.size, 3)

    def render(self, q: np.ndarray | jax.Array) -> np.ndarray:
        """``[N, size, size, 3]`` uint8 frames for the ``[N, q_size]`` positions ``q``."""
        points, root_x = jax.device_get(self.geometry(jnp.asarray(q, jnp.float32)))
        fixed, ground = self.to_pixels(np.asarray(points, np.float64), np.asarray(root_x, np.float64))
        frames = np.empty((len(root_x), *self.frame_shape), np.uint8)
        for i in range(len(root_x)):
            self.draw(fixed[i], ground[i], out=frames[i])
        return frames

    def to_pixels(self, points: np.ndarray, root_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World x-z points ``[N, G, 8, 2]`` to OpenCV's fixed-point pixels (camera centred
        on ``root_x`` ``[N]``), and each frame's row of ground stripes (``ground_rows``)."""
        size, width = self.params.size, self.params.view_width
        scale = size / width
        left = root_x - width / 2
        pix = np.empty(points.shape, np.float64)
        pix[..., 0] = (points[..., 0] - left[:, None, None]) * scale
        pix[..., 1] = self._horizon - points[..., 1] * scale
        fixed = np.round(pix * (1 << _SUBPIXEL_BITS)).astype(np.int32)
        return fixed, self.ground_rows(left * scale)

    def ground_rows(self, left_px: np.ndarray) -> np.ndarray:
        """``[N, size, 3]`` uint8: the ground's colour in each column of each frame whose left
        edge is at ``left_px`` ``[N]`` (world x in pixels). The ground is world-fixed, so its
        stripes slide by the camera's x, sub-pixel: a column shows the mix of the two stripes
        in the share each covers of it (box-filtered, as an anti-aliased edge is)."""
        period, half = self.period_px, self.period_px / 2
        # Measure of the second stripe in [0, t] of the pattern (the integral of the square wave).
        covered = lambda t: half * np.floor(t / period) + np.clip(np.mod(t, period) - half, 0.0, half)
        edges = left_px[:, None] + np.arange(self.params.size + 1)[None]
        share = np.diff(covered(edges), axis=1)[..., None]  # [N, size, 1] in [0, 1]
        first, second = (np.asarray(c, np.float64) for c in _GROUND)
        return np.round(first + share * (second - first)).astype(np.uint8)

    @property
    def _horizon(self) -> float:  # the pixel row of z = 0
        return self.params.size * (1.0 - self.params.ground_fraction)

    def draw(self, fixed: np.ndarray, ground: np.ndarray, out: np.ndarray) -> None:
        """One frame into ``out`` (``[size, size, 3]`` uint8) from ``to_pixels``' output for it."""
        out[:] = self.background
        out[int(self._horizon) + 1:] = ground
        for g, kind in enumerate(self.kinds):
            color = self.colors[g]
            if kind == _BOX:
                cv2.fillConvexPoly(out, cv2.convexHull(fixed[g]), color, cv2.LINE_AA, _SUBPIXEL_BITS)
                continue
            a, b = tuple(fixed[g, 0]), tuple(fixed[g, 1])
            if kind == _SPHERE:
                cv2.circle(out, a, self.radius_px[g], color, -1, cv2.LINE_AA, _SUBPIXEL_BITS)
                continue
            # A capsule (or cylinder) seen from the side: its segment, as thick as its diameter.
            cv2.line(out, a, b, color, self.thickness_px[g], cv2.LINE_AA, _SUBPIXEL_BITS)
            if kind == _CAPSULE:
                cv2.circle(out, a, self.radius_px[g], color, -1, cv2.LINE_AA, _SUBPIXEL_BITS)
                cv2.circle(out, b, self.radius_px[g], color, -1, cv2.LINE_AA, _SUBPIXEL_BITS)


def _background(params: PixelParams) -> tuple[np.ndarray, float]:
    """The sky and the ground line (each frame's stripes go below it), and the stripes' period in px."""
    size = params.size
    period = 2 * params.mark_spacing * size / params.view_width
    image = np.empty((size, size, 3), np.uint8)
    image[:] = _SKY
    horizon = int(size * (1.0 - params.ground_fraction))
    image[horizon + 1:] = _GROUND[0]
    image[horizon] = _GROUND_LINE
    return image, period


def side_view(sys: Any, params: PixelParams | None = None, env_id: str = "this env") -> SideView:
    """The side view of the Brax system ``sys`` (``env.sys``). Every geom but the ground
    plane must be a sphere, capsule, cylinder or box; another type is an error naming it."""
    from brax import kinematics

    params = params or PixelParams()
    types = np.asarray(sys.geom_type)
    bodies = np.asarray(sys.geom_bodyid)
    unsupported = sorted({_MJ_GEOM_NAMES.get(int(t), str(int(t))) for t in types
                          if int(t) != _PLANE and int(t) not in _DRAWN})
    if unsupported:
        raise PowerkitError(f"env.params.pixels: {env_id} has geoms the side view cannot draw "
                            f"({', '.join(unsupported)}; it draws {', '.join(_DRAWN.values())})")
    # Geoms on the world body (the ground plane, a fixed marker) are not bodies of the robot.
    drawn = np.flatnonzero((types != _PLANE) & (bodies > 0))
    if drawn.size == 0:
        raise PowerkitError(f"env.params.pixels: {env_id} has no body geoms to draw")
    kinds = types[drawn]
    size = np.asarray(sys.geom_size)[drawn]
    link = jnp.asarray(bodies[drawn] - 1)  # Brax links are the bodies after the world body
    local_pos = jnp.asarray(np.asarray(sys.geom_pos)[drawn], jnp.float32)
    local_rot = jnp.asarray(np.asarray(sys.geom_quat)[drawn], jnp.float32)
    radius = np.where(kinds == _BOX, 0.0, size[:, 0])
    half_extent = np.where((kinds == _BOX)[:, None], size,
                           np.stack([np.zeros(len(kinds)), np.zeros(len(kinds)),
                                     np.where(kinds == _SPHERE, 0.0, size[:, 1])], axis=1))
    # Each geom as 8 points in its own frame: a box's corners; a segment's two ends (repeated).
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float32)
    segment = np.array([[0, 0, -1], [0, 0, 1]] * 4, np.float32)
    corners = np.where((kinds == _BOX)[:, None, None], signs[None] * half_extent[:, None, :],
                       segment[None] * half_extent[:, None, :]).astype(np.float32)
    corners = jnp.asarray(corners)

    def one(q: jax.Array) -> tuple[jax.Array, jax.Array]:
        x, _ = kinematics.forward(sys, q, jnp.zeros(sys.qd_size(), q.dtype))
        body_pos, body_rot = x.pos[link], x.rot[link]  # [G, 3], [G, 4]
        centre = body_pos + _rotate(body_rot, local_pos)
        rot = _quat_mul(body_rot, local_rot)
        world = centre[:, None, :] + _rotate(rot[:, None, :], corners)  # [G, 8, 3]
        return world[..., (0, 2)], x.pos[0, 0]

    scale = params.size / params.view_width * (1 << _SUBPIXEL_BITS)
    colors = tuple(_BODY_PALETTE[int(b) % len(_BODY_PALETTE)] for b in bodies[drawn] - 1)
    background, period = _background(params)
    return SideView(
        params=params, kinds=tuple(int(k) for k in kinds),
        radius_px=tuple(max(1, int(round(r * scale))) for r in radius),
        thickness_px=tuple(max(1, int(round(2 * r * params.size / params.view_width))) for r in radius),
        colors=colors, background=background, period_px=period, geometry=jax.jit(jax.vmap(one)))
