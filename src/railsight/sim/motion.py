"""Train and camera trajectory: speed profile, body attitude, camera and GNSS antenna.

The locomotive body rides on two bogie pivots ``bogie_spacing_m`` apart on the
main track's centre line (top-of-rail level).  Its forward axis is the CHORD
from the rear to the front pivot (so on curves the body, and the camera on its
nose, sits slightly outside the centre line, as on a real vehicle), its up
axis is perpendicular to the chord in the vertical plane (no cant).  The
camera is ``camera_overhang_m`` ahead of the front pivot, ``camera_height_m``
above the top of rail, pitched down by ``pitch_deg``, and shaken by a small
smooth seeded vibration (roll/pitch/yaw and vertical bounce).  The GNSS
antenna is rigid with the body: the camera sits at ``lever_arm`` (forward,
right, up, metres, body axes) from it — default (8, 0, −1.5): the antenna is
8 m behind and 1.5 m above the camera.

Rotation conventions
--------------------
``R`` maps world ``(E, N, h)`` to OpenCV camera axes (x right, y down,
z forward): ``X_cam = R (X_world − C)``.  The quaternion ``(w, x, y, z)`` is
that same world→camera rotation (COLMAP's ``qvec``).  ``omega, phi, kappa``
(degrees) follow the photogrammetric convention: with the photogrammetric
camera frame (x right, y up, z backward, i.e. OpenCV's with y and z negated),
``M = Rx(ω) · Ry(φ) · Rz(κ)`` is the camera→world rotation (the columns of M
are the photogrammetric camera axes in world coordinates), so
``R = diag(1, −1, −1) · Mᵀ``; see :func:`rotation_from_opk`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from railsight.errors import ParameterError
from railsight.sim.alignment import Alignment

FloatArray = NDArray[np.float64]

_FLIP = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class MotionSpec:
    """Parameters of the run.

    Attributes
    ----------
    speed_kph
        Cruising speed (km/h, 1–160).
    fps
        Frame rate of the camera.
    duration_s
        Length of the recording; ``None`` runs until the camera is ``end_margin_m`` before the end.
    start_chainage_m
        Chainage of the camera at t = 0.
    end_margin_m
        Stop this far before the end of the line when ``duration_s`` is ``None``.
    accel_mps2
        ``None``: constant speed from t = 0; otherwise start from standstill
        with this acceleration up to ``speed_kph`` (or, with ``stop_at_m``,
        the braking and pulling-away rate).
    stop_at_m, stop_s
        With ``accel_mps2``: cruise at ``speed_kph``, brake to a halt with the
        camera at chainage ``stop_at_m``, stand ``stop_s`` seconds and pull
        away again (a stop at a signal).  ``None``: no stop.
    speed_variation
        Relative amplitude of the driver's speed keeping around ``speed_kph``
        (two slow sinusoids, periods ``speed_periods_s``; used when
        ``accel_mps2`` is None).  A real train never holds its speed exactly,
        and the ingest stage needs that variation to match the video clock to
        GNSS time by speed.
    camera_height_m
        Camera centre above the top of rail.
    pitch_deg
        Downward pitch of the optical axis.
    yaw_deg, roll_deg
        Mounting misalignment (yaw to the left positive, roll clockwise seen from behind positive).
    bogie_spacing_m, camera_overhang_m
        Body geometry (body heading from the chord between the bogie pivots).
    lever_arm
        Camera position relative to the GNSS antenna in body axes (forward, right, up), metres.
    vibration_deg, bounce_m, vibration_hz
        RMS-ish amplitude of the mounting vibration (roll/pitch/yaw), of the
        vertical bounce, and its dominant frequency.
    seed
        Seed of the vibration.
    """

    speed_kph: float = 20.0
    fps: float = 30.0
    duration_s: float | None = None
    start_chainage_m: float = 5.0
    end_margin_m: float = 5.0
    accel_mps2: float | None = None
    stop_at_m: float | None = None
    stop_s: float = 0.0
    speed_variation: float = 0.0
    speed_periods_s: tuple[float, float] = (6.0, 15.0)
    camera_height_m: float = 2.5
    pitch_deg: float = 12.0
    yaw_deg: float = 0.0
    roll_deg: float = 0.0
    bogie_spacing_m: float = 12.0
    camera_overhang_m: float = 2.5
    lever_arm: tuple[float, float, float] = (8.0, 0.0, -1.5)
    vibration_deg: float = 0.1
    bounce_m: float = 0.003
    vibration_hz: float = 3.0
    seed: int = 0


@dataclass(frozen=True)
class Trajectory:
    """Per-frame camera poses.

    Attributes
    ----------
    time_s
        ``(F,)`` frame times (video time, exactly ``frame / fps``).
    chainage_m
        ``(F,)`` chainage of the front of the body (camera station on the track).
    speed_mps
        ``(F,)`` speed.
    center
        ``(F, 3)`` camera centres (e, n, h).
    rotation
        ``(F, 3, 3)`` world→camera rotations (OpenCV axes).
    opk_deg
        ``(F, 3)`` omega, phi, kappa (degrees, see module docstring).
    quaternion
        ``(F, 4)`` world→camera quaternions (w, x, y, z).
    antenna
        ``(F, 3)`` GNSS antenna positions at the frame times.
    """

    time_s: FloatArray
    chainage_m: FloatArray
    speed_mps: FloatArray
    center: FloatArray
    rotation: FloatArray
    opk_deg: FloatArray
    quaternion: FloatArray
    antenna: FloatArray

    def __len__(self) -> int:
        return len(self.time_s)


def _rot_x(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_opk(omega_deg: float, phi_deg: float, kappa_deg: float) -> FloatArray:
    """World→camera (OpenCV axes) rotation from photogrammetric omega, phi, kappa in degrees."""
    m = _rot_x(math.radians(omega_deg)) @ _rot_y(math.radians(phi_deg)) @ _rot_z(math.radians(kappa_deg))
    return _FLIP @ m.T


def opk_from_rotation(r: ArrayLike) -> tuple[float, float, float]:
    """Photogrammetric ``(omega, phi, kappa)`` in degrees of a world→camera (OpenCV) rotation."""
    m = (_FLIP @ np.asarray(r, dtype=np.float64)).T
    # M = Rx(ω) Ry(φ) Rz(κ): M[0,2] = sin φ, M[1,2] = −sin ω cos φ, M[2,2] = cos ω cos φ,
    # M[0,0] = cos φ cos κ, M[0,1] = −cos φ sin κ.
    phi = math.asin(max(-1.0, min(1.0, m[0, 2])))
    omega = math.atan2(-m[1, 2], m[2, 2])
    kappa = math.atan2(-m[0, 1], m[0, 0])
    return math.degrees(omega), math.degrees(phi), math.degrees(kappa)


def quaternion_from_rotation(r: ArrayLike) -> FloatArray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix (w ≥ 0)."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        w = math.sqrt(1.0 + tr) / 2.0
        q = np.array([w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w)])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        t = math.sqrt(max(0.0, 1.0 + m[i, i] - m[j, j] - m[k, k])) * 2.0
        q = np.zeros(4)
        q[0] = (m[k, j] - m[j, k]) / t
        q[1 + i] = t / 4.0
        q[1 + j] = (m[j, i] + m[i, j]) / t
        q[1 + k] = (m[k, i] + m[i, k]) / t
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


class Motion:
    """Continuous-time motion of the locomotive along an alignment.

    Parameters
    ----------
    alignment
        The main track's alignment.
    spec
        Motion parameters.
    """

    def __init__(self, alignment: Alignment, spec: MotionSpec | None = None) -> None:
        spec = spec or MotionSpec()
        if not (0.5 <= spec.speed_kph <= 160.0):
            raise ParameterError(f"speed_kph={spec.speed_kph} must be between 0.5 and 160 km/h")
        if not (1.0 <= spec.fps <= 240.0):
            raise ParameterError(f"fps={spec.fps} must be between 1 and 240")
        if not 0.0 <= spec.speed_variation < 0.5:
            raise ParameterError(f"speed_variation={spec.speed_variation} must be in [0, 0.5)")
        if spec.accel_mps2 is not None and not spec.accel_mps2 > 0:
            raise ParameterError(f"accel_mps2={spec.accel_mps2} must be positive (or None for constant speed)")
        if spec.stop_at_m is not None:
            if spec.accel_mps2 is None:
                raise ParameterError("stop_at_m needs accel_mps2 (the braking rate)")
            if not spec.stop_s >= 0:
                raise ParameterError(f"stop_s={spec.stop_s} must be >= 0")
            braking = 0.5 * (spec.speed_kph / 3.6) ** 2 / spec.accel_mps2
            if spec.stop_at_m - braking < spec.start_chainage_m:
                raise ParameterError(
                    f"stop_at_m={spec.stop_at_m}: braking from {spec.speed_kph} km/h takes {braking:.1f} m, "
                    f"more than the run has before it (starts at {spec.start_chainage_m} m)"
                )
        if not (0.5 <= spec.camera_height_m <= 6.0):
            raise ParameterError(f"camera_height_m={spec.camera_height_m} must be between 0.5 and 6 m")
        if not (-10.0 <= spec.pitch_deg <= 60.0):
            raise ParameterError(f"pitch_deg={spec.pitch_deg} must be between -10 and 60 degrees")
        self.alignment = alignment
        self.spec = spec
        self.v = spec.speed_kph / 3.6
        rng = np.random.default_rng([int(spec.seed), 11])
        # Vibration: a few incommensurate sinusoids per channel (smooth, so blur stays consistent).
        self._vib_f = spec.vibration_hz * rng.uniform(0.5, 2.5, size=(4, 5))
        self._vib_p = rng.uniform(0.0, 2.0 * math.pi, size=(4, 5))
        self._vib_a = rng.uniform(0.5, 1.0, size=(4, 5))
        self._vib_a /= np.sqrt((self._vib_a**2).sum(axis=1, keepdims=True) / 2.0)  # unit RMS per channel
        s_end = alignment.length_m - spec.end_margin_m
        if spec.duration_s is None:
            self.duration_s = self.time_at_chainage(s_end)
        else:
            if not spec.duration_s > 0:
                raise ParameterError(f"duration_s={spec.duration_s} must be positive")
            self.duration_s = float(spec.duration_s)
            if self.chainage(self.duration_s) > alignment.length_m + 300.0:
                raise ParameterError(
                    f"duration_s={spec.duration_s} runs past the end of the {alignment.length_m:.0f} m line",
                    hint="shorten the recording or lengthen the line",
                )
        if self.duration_s <= 0:
            raise ParameterError("the line is too short for the start chainage and margins")

    # ------------------------------------------------------------- kinematics
    def chainage(self, t: ArrayLike) -> FloatArray:
        """Chainage of the camera station (front of body) at times ``t``."""
        t = np.asarray(t, dtype=np.float64)
        s0 = self.spec.start_chainage_m
        a = self.spec.accel_mps2
        if a is None:
            return s0 + self.v * t + self._variation_distance(t)
        if self.spec.stop_at_m is not None:
            return self._stop_chainage(t)
        t_acc = self.v / a
        return np.where(t < t_acc, s0 + 0.5 * a * t * t, s0 + 0.5 * a * t_acc**2 + self.v * (t - t_acc))

    def speed(self, t: ArrayLike) -> FloatArray:
        """Speed (m/s) at times ``t``."""
        t = np.asarray(t, dtype=np.float64)
        a = self.spec.accel_mps2
        if a is None:
            return self.v + self._variation_speed(t)
        if self.spec.stop_at_m is not None:
            t1, t2, t3, t4 = self._stop_times()
            return np.select(
                [t < t1, t < t2, t < t3, t < t4], [np.full_like(t, self.v), self.v - a * (t - t1), 0.0 * t, a * (t - t3)], self.v
            )
        return np.minimum(a * t, self.v)

    def _stop_times(self) -> tuple[float, float, float, float]:
        """Start of braking, halt, pulling away, back at speed (s) of a ``stop_at_m`` run."""
        sp = self.spec
        # Only a stop_at_m run stops, and Motion.__init__ requires its accel_mps2.
        assert sp.accel_mps2 is not None and sp.stop_at_m is not None
        a = float(sp.accel_mps2)
        t1 = (float(sp.stop_at_m) - sp.start_chainage_m - 0.5 * self.v**2 / a) / self.v
        t2 = t1 + self.v / a
        t3 = t2 + sp.stop_s
        return t1, t2, t3, t3 + self.v / a

    def _stop_chainage(self, t: FloatArray) -> FloatArray:
        assert self.spec.accel_mps2 is not None and self.spec.stop_at_m is not None  # as in _stop_times
        a = float(self.spec.accel_mps2)
        s_stop = float(self.spec.stop_at_m)
        t1, t2, t3, t4 = self._stop_times()
        s1 = self.spec.start_chainage_m + self.v * t1
        brake = s1 + self.v * (t - t1) - 0.5 * a * (t - t1) ** 2
        away = s_stop + 0.5 * a * (t - t3) ** 2
        after = s_stop + 0.5 * self.v**2 / a + self.v * (t - t4)
        return np.select(
            [t < t1, t < t2, t < t3, t < t4],
            [self.spec.start_chainage_m + self.v * t, brake, np.full_like(t, s_stop), away],
            after,
        )

    def _variation_speed(self, t: FloatArray) -> FloatArray:
        amp = 0.5 * self.spec.speed_variation * self.v
        p1, p2 = self.spec.speed_periods_s
        return amp * np.sin(2.0 * math.pi * t / p1) + amp * np.sin(2.0 * math.pi * t / p2)

    def _variation_distance(self, t: FloatArray) -> FloatArray:
        # Integral of _variation_speed from 0 to t.
        amp = 0.5 * self.spec.speed_variation * self.v
        p1, p2 = self.spec.speed_periods_s
        return amp * p1 / (2.0 * math.pi) * (1.0 - np.cos(2.0 * math.pi * t / p1)) + amp * p2 / (2.0 * math.pi) * (
            1.0 - np.cos(2.0 * math.pi * t / p2)
        )

    def time_at_chainage(self, s: float) -> float:
        """Time at which the camera station reaches chainage ``s``."""
        ds = s - self.spec.start_chainage_m
        a = self.spec.accel_mps2
        if a is None:
            t = ds / self.v
            for _ in range(50):  # Newton on chainage(t) = s; speed stays > 0
                step = (float(self.chainage(t)) - s) / float(self.speed(t))
                t -= step
                if abs(step) < 1e-12:
                    break
            return t
        if self.spec.stop_at_m is not None:
            # The first time the camera is at s (it stands at stop_at_m for stop_s).
            t1, t2, t3, t4 = self._stop_times()
            s_stop = float(self.spec.stop_at_m)
            if s <= self.spec.start_chainage_m + self.v * t1:
                return ds / self.v
            if s <= s_stop:
                return t2 - math.sqrt(max(0.0, 2.0 * (s_stop - s) / a))
            if s <= s_stop + 0.5 * self.v**2 / a:
                return t3 + math.sqrt(2.0 * (s - s_stop) / a)
            return t4 + (s - s_stop - 0.5 * self.v**2 / a) / self.v
        t_acc = self.v / a
        d_acc = 0.5 * a * t_acc**2
        return math.sqrt(2 * ds / a) if ds < d_acc else t_acc + (ds - d_acc) / self.v

    def _vibration(self, t: float) -> FloatArray:
        ph = 2.0 * math.pi * self._vib_f * t + self._vib_p
        return (self._vib_a * np.sin(ph)).sum(axis=1) / math.sqrt(5.0)

    def body_axes(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Body origin (top of rail, front pivot) and forward, right, up unit axes at time ``t``."""
        sp = self.spec
        s_cam = float(self.chainage(t))
        s_front = s_cam - sp.camera_overhang_m
        s_rear = s_front - sp.bogie_spacing_m
        pts = self.alignment.offset_points(np.array([s_front, s_rear]), 0.0)
        f = pts[0] - pts[1]
        f /= np.linalg.norm(f)
        right = np.cross(f, np.array([0.0, 0.0, 1.0]))
        right /= np.linalg.norm(right)
        up = np.cross(right, f)
        return pts[0], f, right, up

    def pose_at(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Camera centre ``(3,)`` and world→camera rotation ``(3, 3)`` at time ``t`` (any time, for blur)."""
        sp = self.spec
        origin, f, right, up = self.body_axes(t)
        vib = self._vibration(t)
        amp = math.radians(sp.vibration_deg)
        roll = math.radians(sp.roll_deg) + amp * vib[0]
        pitch = math.radians(sp.pitch_deg) + amp * vib[1]
        yaw = math.radians(sp.yaw_deg) + amp * vib[2]
        c = origin + sp.camera_overhang_m * f + (sp.camera_height_m + sp.bounce_m * vib[3]) * up
        # Camera axes in body terms: start looking forward (z=f, x=right, y=-up), then yaw (about up),
        # pitch down (about the camera x axis), roll (about the optical axis).
        base = np.stack([right, -up, f])  # rows: camera x, y, z in world
        r = _rot_z(roll) @ _rot_x(pitch) @ _rot_y(yaw) @ base
        return c, r

    def antenna_at(self, t: ArrayLike) -> FloatArray:
        """GNSS antenna positions ``(N, 3)`` at times ``t`` (rigid with the body, no vibration)."""
        sp = self.spec
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.empty((len(t), 3))
        fw, rt, upl = sp.lever_arm
        for i, ti in enumerate(t):
            origin, f, right, up = self.body_axes(float(ti))
            cam_nominal = origin + sp.camera_overhang_m * f + sp.camera_height_m * up
            out[i] = cam_nominal - fw * f - rt * right - upl * up
        return out

    def frame_times(self) -> FloatArray:
        """Frame times ``k / fps`` covering the recording."""
        n = int(math.floor(self.duration_s * self.spec.fps + 1e-9)) + 1
        return np.arange(n) / self.spec.fps

    def trajectory(self, times: ArrayLike | None = None) -> Trajectory:
        """Per-frame poses at ``times`` (default :meth:`frame_times`)."""
        ts = self.frame_times() if times is None else np.asarray(times, dtype=np.float64)
        n = len(ts)
        cen = np.empty((n, 3))
        rot = np.empty((n, 3, 3))
        opk = np.empty((n, 3))
        quat = np.empty((n, 4))
        for i, t in enumerate(ts):
            c, r = self.pose_at(float(t))
            cen[i], rot[i] = c, r
            opk[i] = opk_from_rotation(r)
            quat[i] = quaternion_from_rotation(r)
        return Trajectory(ts, self.chainage(ts), self.speed(ts), cen, rot, opk, quat, self.antenna_at(ts))
