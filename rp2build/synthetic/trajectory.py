"""Route, road plane, motion and timing of a synthetic drive (format independent, float64 throughout).

Convention: everything here lives in the segment-``local`` frame, an ENU frame (x east, y north, z up) that is
``world`` shifted by a constant translation (``world_from_local``, no rotation); its origin is the start of the
route, on the road surface. Times ``tau_s`` are seconds since the segment start ``t0_us`` (the first sweep).

- The route is a circular arc (constant curvature, possibly zero) in the horizontal plane: ``s`` is the
  **horizontal** arc length in metres, ``lateral_m`` the horizontal offset to the left of the centre line.
- The road surface is one plane per segment, ``z = grad_x x + grad_y y`` in ``local`` (grade along the start
  heading and cross-slope across it), so the truth plane is exact.
- A body on the route has its origin on the plane, x along the route tangent (in the plane), z along the
  plane's up normal; the ego vehicle adds a small suspension pitch/roll about its origin (rear axle, on the ground).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rp2build.errors import ShapeError
from rp2build.synthetic.optics import rotation_rpy

#: Frame period of the drive (10 Hz), microseconds.
FRAME_PERIOD_US = 100_000
#: Duration of one TOP sweep, seconds: column ``c`` of ``W`` fires at ``(c + 0.5) / W * SWEEP_S`` after the
#: frame timestamp.
SWEEP_S = 0.1
#: ``vehicle_pose`` of a frame is the pose at mid-sweep, this long after ``key.frame_timestamp_micros``.
VEHICLE_POSE_OFFSET_S = 0.05
#: A camera's exposure is this long before the moment the TOP sweep crosses the camera's optical axis
#: (FRONT: 0.05 - 0.005 = 45 ms after the sweep start).
CAMERA_LEAD_S = 0.005

_STRAIGHT = 1e-12


def sweep_fraction_of_azimuth(azimuth_vehicle_rad: float) -> float:
    """Fraction of the sweep (0..1) at which the TOP lidar looks along a ``vehicle`` azimuth.

    Convention: matches ``range_image.column_azimuths``: the column looking along vehicle azimuth ``a``
    (0 = forward, +pi/2 = left) is fired at fraction ``(1 - a / pi) / 2``, so forward is mid-sweep and the
    sweep turns clockwise seen from above (left, forward, right).
    """
    a = float(np.arctan2(np.sin(azimuth_vehicle_rad), np.cos(azimuth_vehicle_rad)))
    return (1.0 - a / np.pi) / 2.0


def camera_pose_offset_s(azimuth_vehicle_rad: float) -> float:
    """Time of a camera's exposure (its ``pose_timestamp``) after the sweep start, seconds, rounded to 0.5 ms."""
    return round((sweep_fraction_of_azimuth(azimuth_vehicle_rad) * SWEEP_S - CAMERA_LEAD_S) * 2000.0) / 2000.0


@dataclass(frozen=True)
class RoadPlane:
    """The road surface in ``local``: ``z = grad_x x + grad_y y`` (through the local origin)."""

    grad_x: float
    grad_y: float

    @property
    def normal_local(self) -> np.ndarray:
        """(3,) float64 unit up normal ``m`` (same in ``world``: ``world_from_local`` has no rotation)."""
        n = np.array([-self.grad_x, -self.grad_y, 1.0])
        return n / np.linalg.norm(n)

    def z_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height of the road surface above the local xy plane at (x, y), metres, any shape."""
        return self.grad_x * np.asarray(x, np.float64) + self.grad_y * np.asarray(y, np.float64)

    def height_of(self, points_local: np.ndarray) -> np.ndarray:
        """(N,) signed height along the normal of (N, 3) ``local`` points, metres (positive above)."""
        return np.asarray(points_local, np.float64) @ self.normal_local

    def offset_in_world(self, world_from_local: np.ndarray) -> float:
        """``e`` of the world form ``m · X = e`` of this plane."""
        return float(self.normal_local @ np.asarray(world_from_local, np.float64)[:3, 3])


@dataclass(frozen=True)
class Route:
    """A circular arc on the road plane, starting at the local origin with heading ``heading0_rad``.

    Attributes:
        heading0_rad: heading at ``s = 0``, radians counter-clockwise from local +x (east).
        curvature_per_m: signed curvature (positive turns left), 1/m; 0 is a straight road.
        plane: the road surface.
    """

    heading0_rad: float
    curvature_per_m: float
    plane: RoadPlane

    def heading(self, s_m: np.ndarray) -> np.ndarray:
        """Heading (rad) of the centre line at arc length ``s_m`` (any shape)."""
        return self.heading0_rad + self.curvature_per_m * np.asarray(s_m, np.float64)

    def xy(self, s_m: np.ndarray, lateral_m: np.ndarray | float = 0.0) -> np.ndarray:
        """(…, 2) local xy of the point at arc length ``s_m`` and left offset ``lateral_m`` (broadcast)."""
        s, lat = np.broadcast_arrays(np.asarray(s_m, np.float64), np.asarray(lateral_m, np.float64))
        h0, k = self.heading0_rad, self.curvature_per_m
        h = h0 + k * s
        if abs(k) < _STRAIGHT:
            x, y = s * np.cos(h0), s * np.sin(h0)
        else:
            x = (np.sin(h) - np.sin(h0)) / k
            y = (np.cos(h0) - np.cos(h)) / k
        return np.stack([x - lat * np.sin(h), y + lat * np.cos(h)], axis=-1)

    def point(self, s_m: np.ndarray, lateral_m: np.ndarray | float = 0.0, height_m: np.ndarray | float = 0.0):
        """(…, 3) local point at (s, lateral) on the plane, raised vertically by ``height_m``."""
        xy = self.xy(s_m, lateral_m)
        z = self.plane.z_at(xy[..., 0], xy[..., 1]) + np.asarray(height_m, np.float64)
        return np.concatenate([xy, z[..., None]], axis=-1)

    def station(self, xy_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`xy`: arc length and left offset of local points (…, 2) -> ((…), (…))."""
        p = np.asarray(xy_local, np.float64)
        h0, k = self.heading0_rad, self.curvature_per_m
        if abs(k) < _STRAIGHT:
            s = p[..., 0] * np.cos(h0) + p[..., 1] * np.sin(h0)
            lat = -p[..., 0] * np.sin(h0) + p[..., 1] * np.cos(h0)
            return s, lat
        radius = 1.0 / k
        cx, cy = -radius * np.sin(h0), radius * np.cos(h0)
        vx, vy = p[..., 0] - cx, p[..., 1] - cy
        rho = np.hypot(vx, vy)
        lat = radius - np.sign(radius) * rho
        # The unit left vector at the point is -sign(R) v / rho; heading = atan2(-left_x, left_y).
        sg = np.sign(radius)
        h = np.arctan2(sg * vx, -sg * vy)
        dh = np.arctan2(np.sin(h - h0), np.cos(h - h0))
        return dh / k, lat

    def frames_on_plane(self, s_m: np.ndarray, lateral_m: np.ndarray | float = 0.0) -> np.ndarray:
        """(N, 4, 4) ``local_from_body`` of bodies standing on the road plane at (s, lateral).

        x along the route tangent (in the plane), z the plane's up normal, y = z × x (left).
        """
        s = np.atleast_1d(np.asarray(s_m, np.float64))
        lat = np.broadcast_to(np.asarray(lateral_m, np.float64), s.shape)
        h = self.heading(s)
        g = self.plane
        fwd = np.stack([np.cos(h), np.sin(h), g.grad_x * np.cos(h) + g.grad_y * np.sin(h)], axis=-1)
        fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
        up = np.broadcast_to(g.normal_local, fwd.shape)
        left = np.cross(up, fwd)
        out = np.zeros(s.shape + (4, 4))
        out[..., :3, 0], out[..., :3, 1], out[..., :3, 2] = fwd, left, up
        out[..., :3, 3] = self.point(s, lat)
        out[..., 3, 3] = 1.0
        return out

    def frames_upright(self, s_m: np.ndarray, lateral_m: np.ndarray | float = 0.0, height_m=0.0) -> np.ndarray:
        """(N, 4, 4) ``local_from_body`` of upright bodies (z = local up, x = horizontal route tangent)."""
        s = np.atleast_1d(np.asarray(s_m, np.float64))
        lat = np.broadcast_to(np.asarray(lateral_m, np.float64), s.shape)
        h = self.heading(s)
        out = np.zeros(s.shape + (4, 4))
        out[..., 0, 0], out[..., 1, 0] = np.cos(h), np.sin(h)
        out[..., 0, 1], out[..., 1, 1] = -np.sin(h), np.cos(h)
        out[..., 2, 2] = 1.0
        out[..., :3, 3] = self.point(s, lat, height_m)
        out[..., 3, 3] = 1.0
        return out


@dataclass(frozen=True)
class Suspension:
    """Body pitch and roll oscillation (radians) of a moving car: ``a sin(2 pi f tau + phase)``."""

    pitch_amp_rad: float = 0.0
    pitch_freq_hz: float = 1.3
    pitch_phase_rad: float = 0.0
    roll_amp_rad: float = 0.0
    roll_freq_hz: float = 0.9
    roll_phase_rad: float = 0.0

    def roll_pitch(self, tau_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(tau_s, np.float64)
        pitch = self.pitch_amp_rad * np.sin(2 * np.pi * self.pitch_freq_hz * t + self.pitch_phase_rad)
        roll = self.roll_amp_rad * np.sin(2 * np.pi * self.roll_freq_hz * t + self.roll_phase_rad)
        return roll, pitch


@dataclass(frozen=True)
class Mover:
    """A body that drives along the route at constant speed: the ego vehicle or another car.

    Attributes:
        route: the route it follows.
        s0_m: arc length at ``tau = 0``.
        speed_mps: horizontal speed along the route (0 = standing still); negative drives against ``s``.
        lateral_m: left offset of its path from the centre line.
        facing_back: true for oncoming traffic (body x points towards decreasing ``s``).
        suspension: body oscillation (None = rigid).
    """

    route: Route
    s0_m: float
    speed_mps: float
    lateral_m: float
    facing_back: bool = False
    suspension: Suspension | None = None

    def s_at(self, tau_s: np.ndarray) -> np.ndarray:
        return self.s0_m + self.speed_mps * np.asarray(tau_s, np.float64)

    def local_from_body(self, tau_s: np.ndarray | float) -> np.ndarray:
        """(N, 4, 4) float64 ``local_from_body`` at times ``tau_s`` (N,) (a scalar gives N = 1)."""
        tau = np.atleast_1d(np.asarray(tau_s, np.float64))
        if tau.ndim != 1:
            raise ShapeError(f"tau_s: expected shape (N,), got {tau.shape}")
        out = self.route.frames_on_plane(self.s_at(tau), self.lateral_m)
        if self.facing_back:
            flip = np.diag([-1.0, -1.0, 1.0])
            out[:, :3, :3] = out[:, :3, :3] @ flip
        if self.suspension is not None:
            roll, pitch = self.suspension.roll_pitch(tau)
            out[:, :3, :3] = out[:, :3, :3] @ rotation_rpy(roll, pitch, np.zeros_like(roll))
        return out

    def linear_velocity(self, tau_s: np.ndarray | float) -> np.ndarray:
        """(N, 3) float64 velocity of the body origin in ``local`` (= ``world`` axes), m/s.

        ``speed_mps`` is the rate of the centre-line arc length; at ``lateral_m`` to the left of the centre line
        of a curve (curvature ``k``) the body moves at ``speed (1 - k lateral)``.
        """
        tau = np.atleast_1d(np.asarray(tau_s, np.float64))
        h = self.route.heading(self.s_at(tau))
        g = self.route.plane
        v = self.speed_mps * (1.0 - self.route.curvature_per_m * self.lateral_m)
        return np.stack([v * np.cos(h), v * np.sin(h), v * (g.grad_x * np.cos(h) + g.grad_y * np.sin(h))], -1)

    def angular_velocity(self, tau_s: np.ndarray | float, step_s: float = 1e-4) -> np.ndarray:
        """(N, 3) float64 angular velocity in ``local`` (= ``world`` axes), rad/s, by central differences."""
        tau = np.atleast_1d(np.asarray(tau_s, np.float64))
        r_plus = self.local_from_body(tau + step_s)[:, :3, :3]
        r_minus = self.local_from_body(tau - step_s)[:, :3, :3]
        delta = r_plus @ np.transpose(r_minus, (0, 2, 1))
        return _rotation_log(delta) / (2.0 * step_s)

    def angular_velocity_body(self, tau_s: np.ndarray | float, step_s: float = 1e-4) -> np.ndarray:
        """(N, 3) float64 angular velocity in the **body** axes (Waymo: vehicle axes), rad/s.

        Convention: ``R(t + dt) = R(t) Exp(dt [w]x)`` (right-multiplied), ``w = R(t)ᵀ w_world``; central
        differences ``log(R(t - h)ᵀ R(t + h)) / 2h``.
        """
        tau = np.atleast_1d(np.asarray(tau_s, np.float64))
        r_plus = self.local_from_body(tau + step_s)[:, :3, :3]
        r_minus = self.local_from_body(tau - step_s)[:, :3, :3]
        return _rotation_log(np.transpose(r_minus, (0, 2, 1)) @ r_plus) / (2.0 * step_s)


def _rotation_log(rot: np.ndarray) -> np.ndarray:
    """(N, 3) axis-angle vectors of (N, 3, 3) rotations (small and moderate angles)."""
    cos = np.clip((np.trace(rot, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    vee = np.stack([rot[:, 2, 1] - rot[:, 1, 2], rot[:, 0, 2] - rot[:, 2, 0], rot[:, 1, 0] - rot[:, 0, 1]], -1)
    sin = np.sin(angle)
    scale = np.where(sin > 1e-12, angle / np.where(sin > 1e-12, 2.0 * sin, 1.0), 0.5)
    return vee * scale[:, None]


def rpy_from_rotations(rot: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw (Waymo ``R = Rz(yaw) Ry(pitch) Rx(roll)``) of (N, 3, 3) rotations."""
    r = np.asarray(rot, np.float64)
    pitch = np.arcsin(np.clip(-r[:, 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    yaw = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)
