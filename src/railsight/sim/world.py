"""The synthetic world: track, ballast bed, masts and ground-control targets, and its truth.

Everything is described in track coordinates ``(s, d, z)`` of the main track
(track 0): chainage ``s`` along its alignment, lateral offset ``d`` (left
positive) and height ``z`` relative to the top of rail at that chainage
(constant grade).  A second track shares the alignment as a parallel
offset curve at ``track_spacing_m``.  Track geometry on top of that design
(cant, geometry faults, track shifts) moves the rails, never the ground.

Conventions fixed here (others rely on them):

* Top of rail is ``z = 0``; the rail head is ``rail_head_width_m`` (72 mm,
  60E1) wide and the rail is modelled as a solid box from the head top down
  to the sleeper top at ``z = -(rail_height_m + pad_m)`` = -0.18 m.
* The running edge (EN 13848 gauge point) is the inner face of the head,
  ``gauge_point_depth_m`` = 14 mm below the top; nominal gauge 1.435 m
  between running edges, so the rail head centre is at ±(gauge/2 + head/2).
* A gauge defect moves ONE rail outward (``amplitude_mm`` > 0 widens) over
  ``length_m`` with linear ramps of ``ramp_m`` either side; it is in the
  rendered geometry and in the truth alike.
* ArUco targets (``DICT_4X4_50`` by default): ``target_size_m`` is the side of
  the BLACK square (the four corners cv2.aruco detects, and the
  ``markerLength`` of OpenCV's pose functions).  The plate adds a white
  quiet zone one module wide on each side (plate side = size × 8/6 for
  4×4 markers).  Targets lie flat (horizontal), 5 mm above the ground,
  edges aligned with the track; the marker's top edge points forward
  (increasing chainage) so it reads upright in the forward camera.  The
  surveyed point is the marker centre.  Corners are in OpenCV's order:
  top-left, top-right, bottom-right, bottom-left (forward-left,
  forward-right, back-right, back-left).
* Cant (``cant_mm``): full on circular arcs, the outer rail high; linear
  along each clothoid between its ends' values (so linear in curvature), 0 on
  straights.  It turns the two rail tops of each track ±½ cant about that
  track's centre line; their lateral offsets (the gauge, seen from above) are
  left as they are (the 1 − cos of a 100 mm cant is 1.7 mm at the rail).
* Cross-level = z(left rail top) − z(right rail top), left and right seen in
  the direction of increasing chainage: on a left-hand curve (κ > 0) the
  outer rail is the right one and the cross-level is −cant.
* A geometry fault (:class:`GeometryFault`) is a raised-cosine bump
  ``½ (1 − cos 2π u)``, ``u = (s − chainage_m) / length_m`` in [0, 1]: it
  starts at ``chainage_m``, peaks at ``chainage_m + length_m / 2`` with
  ``amplitude_mm`` and is back at 0 at ``chainage_m + length_m``.
* A track shift (:class:`TrackShift`) moves the whole track (both rails and
  its centre line) by ``lateral_mm`` (+ left) and ``vertical_mm`` (+ up)
  between ``from_m`` and ``to_m``, ramping linearly over ``ramp_m`` INSIDE
  the stretch: nothing moves outside ``[from_m, to_m]``.
* Only the rails move: sleepers, ballast and ground stay where the design
  puts them (the shifts are millimetres to centimetres; a rail top lowered
  by cant still stands above its sleeper, the rail's box only shortens).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.errors import ParameterError
from railsight.sim.alignment import Alignment, AlignmentSpec, elements_from_spec

FloatArray = NDArray[np.float64]

#: Columns of the truth ``geometry.csv``: cross-level = z(left) − z(right) rail top;
#: lateral = a rail's lateral move from its nominal place (+ left; gauge defects,
#: alignment faults and track shifts); dz = a rail top's height above the design
#: top of rail; curvature of the track's design centre line, 1000/R, + left.
GEOMETRY_COLUMNS = (
    "track_id", "chainage_m", "cross_level_mm", "lateral_left_mm", "lateral_right_mm",
    "dz_left_mm", "dz_right_mm", "curvature_per_km",
)


@dataclass(frozen=True)
class GaugeDefect:
    """A local gauge deviation made by moving one rail outward.

    Attributes
    ----------
    chainage_m
        Start of the full-amplitude section (after the entry ramp).
    length_m
        Length at full amplitude.
    amplitude_mm
        Gauge change (positive widens).
    ramp_m
        Length of each linear ramp.
    rail
        ``"left"`` or ``"right"``: the rail that moves.
    track
        Track index (0 = main track, 1 = second track).
    """

    chainage_m: float = 200.0
    length_m: float = 8.0
    amplitude_mm: float = 20.0
    ramp_m: float = 2.0
    rail: str = "left"
    track: int = 0


#: Kinds of :class:`GeometryFault`.
FAULT_KINDS = ("twist", "alignment", "level")


@dataclass(frozen=True)
class GeometryFault:
    """A local track-geometry fault: a raised-cosine bump over ``length_m``.

    Attributes
    ----------
    kind
        ``"twist"``: the cross-level changes by ``amplitude_mm`` (and back),
        one rail's height moving: the left rail rises by the amplitude
        (``rail`` ``"left"`` or ``"both"``), or the right rail drops by it
        (``rail="right"``); either way the cross-level changes by
        +``amplitude_mm`` at the peak.
        ``"alignment"``: a lateral offset (+ to the left) of both rails
        (``rail="both"``, the centre line moves with them) or of one rail
        (the gauge then changes too).
        ``"level"``: a vertical bump (+ up, a dip is negative) of both rails
        or of one.
    chainage_m
        Start of the bump (it peaks at ``chainage_m + length_m / 2``).
    length_m
        Length of the bump (> 0).
    amplitude_mm
        Peak value, millimetres (|amplitude| ≤ 100).
    track
        Track index (0 = main track, 1 = second track).
    rail
        ``"both"``, ``"left"`` or ``"right"``.
    """

    kind: str
    chainage_m: float
    length_m: float
    amplitude_mm: float
    track: int = 0
    rail: str = "both"

    @property
    def peak_chainage_m(self) -> float:
        """Chainage of the full amplitude."""
        return self.chainage_m + 0.5 * self.length_m

    def bump(self, s: NDArray) -> FloatArray:
        """The fault's value in metres at chainages ``s`` (0 outside it)."""
        s = np.asarray(s, dtype=np.float64)
        u = (s - self.chainage_m) / self.length_m
        inside = (u >= 0.0) & (u <= 1.0)
        return np.where(inside, 0.5 * (1.0 - np.cos(2.0 * np.pi * u)), 0.0) * (self.amplitude_mm / 1000.0)


@dataclass(frozen=True)
class TrackShift:
    """A shift of a whole track over a stretch (a second campaign's known change).

    Attributes
    ----------
    from_m, to_m
        The stretch; nothing moves outside it.
    lateral_mm
        Lateral shift, + to the left (|shift| ≤ 200 mm).
    vertical_mm
        Vertical shift, + up (|shift| ≤ 100 mm).
    ramp_m
        Linear ramps from 0 to the full shift, inside the stretch at either
        end (``2 ramp_m ≤ to_m − from_m``).
    track
        Track index.
    """

    from_m: float
    to_m: float
    lateral_mm: float
    vertical_mm: float = 0.0
    ramp_m: float = 2.0
    track: int = 0

    def profile(self, s: NDArray) -> FloatArray:
        """0 outside the stretch, 1 at full shift, linear over the ramps."""
        s = np.asarray(s, dtype=np.float64)
        if self.ramp_m <= 0:
            return ((s >= self.from_m) & (s <= self.to_m)).astype(np.float64)
        xs = [self.from_m, self.from_m + self.ramp_m, self.to_m - self.ramp_m, self.to_m]
        return np.interp(s, xs, [0.0, 1.0, 1.0, 0.0], left=0.0, right=0.0)


@dataclass(frozen=True)
class WorldSpec:
    """All parameters of the synthetic corridor (frozen; same spec + seed → same world).

    Attributes
    ----------
    alignment
        Horizontal and vertical alignment of the main track.
    gauge_m, rail_head_width_m, rail_height_m, pad_m, gauge_point_depth_m
        Track and rail geometry (60E1 on a pad; rail top 0.18 m above sleeper top).
    sleeper_length_m, sleeper_width_m, sleeper_pitch_m, sleeper_proud_m
        Sleepers (sleeper top stands ``sleeper_proud_m`` above the ballast).
    shoulder_m, ballast_slope, ballast_depth_m, cess_width_m, field_drop_m, field_slope
        Cross-section: ballast shoulder beyond the sleeper ends, side slope
        (horizontal per vertical), depth of the crest above the cess, cess
        width, and a further drop to the fields.
    second_track, track_spacing_m
        ``None``, ``"left"`` or ``"right"``, and centre-line spacing.
    gauge_defects
        Local gauge defects.
    mast_spacing_m, mast_side, mast_offset_m, mast_radius_m, mast_height_m
        Catenary masts (vertical cylinders) beside the outermost track on
        ``mast_side`` (``"left"``, ``"right"`` or ``"both"``), at
        ``mast_offset_m`` from that track's centre line.
    target_spacing_m, target_size_m, target_offset_m, target_start_m, target_dictionary
        ArUco ground-control targets, alternately left/right, starting on the left.
    cable_trough_d_m, cable_trough_width_m
        A covered concrete cable trough beside the line (a parallel
        distractor for rail detection): lateral offset of its centre from the
        main track's centre line (None: none) and its width.  Flush with the
        ground; only the top-down orthophoto renderer (:mod:`railsight.sim.ortho`)
        draws it, so camera renders are unchanged.
    seed
        Seed of every random choice (texture, sleeper shading, small target jitter).
    cant_mm
        Design cant on the circular arcs (outer rail high), ramped linearly
        along the transitions; 0 on straights (0 to 200 mm).
    geometry_faults
        Twist, alignment and level faults (:class:`GeometryFault`).
    track_shifts
        Shifts of a whole track over a stretch (:class:`TrackShift`).
    """

    alignment: AlignmentSpec = field(default_factory=AlignmentSpec)
    gauge_m: float = 1.435
    rail_head_width_m: float = 0.072
    rail_height_m: float = 0.172
    pad_m: float = 0.008
    gauge_point_depth_m: float = 0.014
    sleeper_length_m: float = 2.6
    sleeper_width_m: float = 0.24
    sleeper_pitch_m: float = 0.6
    sleeper_proud_m: float = 0.03
    shoulder_m: float = 0.45
    ballast_slope: float = 1.5
    ballast_depth_m: float = 0.45
    cess_width_m: float = 1.3
    field_drop_m: float = 0.5
    field_slope: float = 3.0
    second_track: str | None = None
    track_spacing_m: float = 4.5
    gauge_defects: tuple[GaugeDefect, ...] = ()
    mast_spacing_m: float = 50.0
    mast_side: str = "right"
    mast_offset_m: float = 3.6
    mast_radius_m: float = 0.15
    mast_height_m: float = 7.0
    target_spacing_m: float = 25.0
    target_size_m: float = 0.6
    target_offset_m: float = 3.0
    target_start_m: float = 15.0
    target_dictionary: str = "DICT_4X4_50"
    cable_trough_d_m: float | None = None
    cable_trough_width_m: float = 0.45
    seed: int = 0
    cant_mm: float = 0.0
    geometry_faults: tuple[GeometryFault, ...] = ()
    track_shifts: tuple[TrackShift, ...] = ()


@dataclass(frozen=True)
class Target:
    """One ground-control target.

    Attributes
    ----------
    id
        ArUco marker id (the ``id`` in gcps.csv).
    s, d
        Track coordinates of the centre.
    center
        ``(e, n, h)`` of the marker centre (the surveyed point).
    corners
        ``(4, 3)`` world corners of the black square, OpenCV order.
    yaw
        Mathematical heading (rad) of the marker's "up" (forward) edge direction.
    """

    id: int
    s: float
    d: float
    center: tuple[float, float, float]
    corners: FloatArray
    yaw: float


@dataclass(frozen=True)
class Mast:
    """A catenary mast: vertical cylinder.

    Attributes
    ----------
    s, d
        Track coordinates of the axis.
    e, n
        World position of the axis.
    base_h, top_h
        Heights of the foot and the top.
    """

    s: float
    d: float
    e: float
    n: float
    base_h: float
    top_h: float


def _check_spec(spec: WorldSpec) -> None:
    positive = [
        "gauge_m", "rail_head_width_m", "rail_height_m", "sleeper_length_m", "sleeper_width_m",
        "sleeper_pitch_m", "ballast_slope", "ballast_depth_m", "cess_width_m", "mast_spacing_m",
        "mast_radius_m", "mast_height_m", "target_spacing_m", "target_size_m", "track_spacing_m",
    ]
    for name in positive:
        v = getattr(spec, name)
        if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
            raise ParameterError(f"world {name}={v!r} must be a positive number")
    if spec.sleeper_width_m >= spec.sleeper_pitch_m:
        raise ParameterError(f"world sleeper_width_m={spec.sleeper_width_m} must be below sleeper_pitch_m")
    if spec.second_track not in (None, "left", "right"):
        raise ParameterError(f"world second_track={spec.second_track!r} must be None, 'left' or 'right'")
    if spec.cable_trough_d_m is not None and not (
        math.isfinite(spec.cable_trough_d_m) and 0.05 <= spec.cable_trough_width_m <= 2.0
    ):
        raise ParameterError("world cable_trough_d_m must be finite and cable_trough_width_m in [0.05, 2] m")
    if spec.mast_side not in ("left", "right", "both"):
        raise ParameterError(f"world mast_side={spec.mast_side!r} must be 'left', 'right' or 'both'")
    if spec.second_track and spec.track_spacing_m < spec.sleeper_length_m + 0.5:
        raise ParameterError(f"world track_spacing_m={spec.track_spacing_m} is too small for the sleepers")
    for g in spec.gauge_defects:
        if g.rail not in ("left", "right"):
            raise ParameterError(f"gauge defect rail={g.rail!r} must be 'left' or 'right'")
        if g.track not in (0, 1) or (g.track == 1 and not spec.second_track):
            raise ParameterError(f"gauge defect track={g.track} does not exist")
        if g.length_m < 0 or g.ramp_m < 0 or abs(g.amplitude_mm) > 100:
            raise ParameterError("gauge defect length_m/ramp_m must be ≥ 0 and |amplitude_mm| ≤ 100")
    if not (math.isfinite(spec.cant_mm) and 0.0 <= spec.cant_mm <= 200.0):
        raise ParameterError(f"world cant_mm={spec.cant_mm!r} must be between 0 and 200 mm")
    n_tracks = 2 if spec.second_track else 1
    for f in spec.geometry_faults:
        if f.kind not in FAULT_KINDS:
            raise ParameterError(f"geometry fault kind={f.kind!r} must be one of {', '.join(FAULT_KINDS)}")
        if f.rail not in ("both", "left", "right"):
            raise ParameterError(f"geometry fault rail={f.rail!r} must be 'both', 'left' or 'right'")
        if not (isinstance(f.track, int) and 0 <= f.track < n_tracks):
            raise ParameterError(f"geometry fault track={f.track} does not exist")
        nums = (f.chainage_m, f.length_m, f.amplitude_mm)
        if not (all(math.isfinite(v) for v in nums) and f.length_m > 0 and abs(f.amplitude_mm) <= 100):
            raise ParameterError(f"geometry fault {f.kind}: length_m must be > 0 and |amplitude_mm| ≤ 100")
    for sh in spec.track_shifts:
        vals = (sh.from_m, sh.to_m, sh.lateral_mm, sh.vertical_mm, sh.ramp_m)
        if not all(math.isfinite(v) for v in vals):
            raise ParameterError("track shift values must be finite numbers")
        if not (isinstance(sh.track, int) and 0 <= sh.track < n_tracks):
            raise ParameterError(f"track shift track={sh.track} does not exist")
        if not (sh.ramp_m >= 0 and sh.to_m - sh.from_m >= 2 * sh.ramp_m and sh.to_m > sh.from_m):
            raise ParameterError(
                f"track shift {sh.from_m:g}-{sh.to_m:g} m must end after it starts and hold both "
                f"{sh.ramp_m:g} m ramps (to_m - from_m >= 2 ramp_m)"
            )
        if abs(sh.lateral_mm) > 200 or abs(sh.vertical_mm) > 100:
            raise ParameterError("track shift |lateral_mm| must be ≤ 200 and |vertical_mm| ≤ 100")
    # Rail tops must stay above the sleeper tops the rail boxes stand on.
    worst = 0.5 * spec.cant_mm + sum(abs(f.amplitude_mm) for f in spec.geometry_faults if f.kind != "alignment")
    worst += sum(abs(sh.vertical_mm) for sh in spec.track_shifts)
    if worst > 150.0:
        raise ParameterError(
            f"world cant, twist/level faults and vertical shifts add up to {worst:.0f} mm at a rail; keep it ≤ 150 mm"
        )


class World:
    """A built world: alignment, cross-section, objects and the truth.

    Parameters
    ----------
    spec
        The world parameters.
    """

    def __init__(self, spec: WorldSpec | None = None) -> None:
        spec = spec or WorldSpec()
        _check_spec(spec)
        self.spec = spec
        a = spec.alignment
        self.alignment = Alignment(
            elements_from_spec(a), origin=a.origin, azimuth_deg=a.azimuth_deg, grade=a.grade
        )
        self.rng_seed = int(spec.seed)
        offs = [0.0]
        if spec.second_track == "left":
            offs.append(spec.track_spacing_m)
        elif spec.second_track == "right":
            offs.append(-spec.track_spacing_m)
        #: Lateral offsets of the track centre lines (track 0 first).
        self.track_offsets: tuple[float, ...] = tuple(offs)
        self.rail_top_above_sleeper = spec.rail_height_m + spec.pad_m
        self.sleeper_top_z = -self.rail_top_above_sleeper
        self.ballast_z = self.sleeper_top_z - spec.sleeper_proud_m
        self.profile_d, self.profile_z = self._profile()
        self.masts = self._masts()
        self.targets = self._targets()

    # ---------------------------------------------------------------- geometry
    @property
    def rail_offset_nominal(self) -> float:
        """Lateral distance from a track centre line to a rail-head centre."""
        return 0.5 * self.spec.gauge_m + 0.5 * self.spec.rail_head_width_m

    def defect_shift(self, track: int, side: str, s: NDArray) -> NDArray:
        """Outward shift (metres) of a rail at chainages ``s`` from its gauge defects."""
        s = np.asarray(s)
        out = np.zeros(s.shape, dtype=s.dtype if np.issubdtype(s.dtype, np.floating) else np.float64)
        for g in self.spec.gauge_defects:
            if g.track != track or g.rail != side:
                continue
            a = g.amplitude_mm / 1000.0
            xs = [g.chainage_m - g.ramp_m - 1e-9, g.chainage_m, g.chainage_m + g.length_m, g.chainage_m + g.length_m + g.ramp_m + 1e-9]
            out = out + np.interp(s, xs, [0.0, a, a, 0.0], left=0.0, right=0.0).astype(out.dtype)
        return out

    def rail_offset(self, track: int, side: str, s: NDArray) -> NDArray:
        """Lateral offset ``d`` of the rail-head centre of ``side`` rail of ``track`` at chainages ``s``.

        Gauge defects, alignment faults and lateral track shifts included.
        """
        sign = 1.0 if side == "left" else -1.0
        c = self.track_offsets[track]
        d = c + sign * (self.rail_offset_nominal + self.defect_shift(track, side, s))
        if self._has_lateral:
            d = d + self.rail_lateral(track, side, s).astype(d.dtype, copy=False)
        return d

    @property
    def _has_lateral(self) -> bool:
        sp = self.spec
        return any(f.kind == "alignment" for f in sp.geometry_faults) or any(sh.lateral_mm for sh in sp.track_shifts)

    @property
    def has_heights(self) -> bool:
        """Whether any rail top leaves the design's top-of-rail level (cant, twist/level faults, vertical shifts)."""
        sp = self.spec
        return (
            sp.cant_mm != 0
            or any(f.kind in ("twist", "level") for f in sp.geometry_faults)
            or any(sh.vertical_mm for sh in sp.track_shifts)
        )

    def max_rail_top_dz(self) -> float:
        """An upper bound (metres) of ``|rail_top_dz|`` anywhere."""
        sp = self.spec
        mm = 0.5 * sp.cant_mm + sum(abs(f.amplitude_mm) for f in sp.geometry_faults if f.kind != "alignment")
        return (mm + sum(abs(sh.vertical_mm) for sh in sp.track_shifts)) / 1000.0

    def max_lateral_shift(self) -> float:
        """An upper bound (metres) of a rail's lateral move from alignment faults and track shifts."""
        sp = self.spec
        mm = sum(abs(f.amplitude_mm) for f in sp.geometry_faults if f.kind == "alignment")
        return (mm + sum(abs(sh.lateral_mm) for sh in sp.track_shifts)) / 1000.0

    def track_lateral(self, track: int, s: NDArray) -> FloatArray:
        """Lateral move (metres, + left) of the whole track: alignment faults on both rails, lateral shifts."""
        s = np.asarray(s, dtype=np.float64)
        out = np.zeros(s.shape)
        for f in self.spec.geometry_faults:
            if f.kind == "alignment" and f.track == track and f.rail == "both":
                out += f.bump(s)
        for sh in self.spec.track_shifts:
            if sh.track == track and sh.lateral_mm:
                out += sh.profile(s) * (sh.lateral_mm / 1000.0)
        return out

    def rail_lateral(self, track: int, side: str, s: NDArray) -> FloatArray:
        """Lateral move (metres, + left) of one rail: :meth:`track_lateral` plus its own alignment faults."""
        out = self.track_lateral(track, s)
        for f in self.spec.geometry_faults:
            if f.kind == "alignment" and f.track == track and f.rail == side:
                out = out + f.bump(s)
        return out

    def design_cant(self, s: NDArray) -> FloatArray:
        """Design cross-level (metres) at chainages ``s``: ∓cant on arcs turning left / right, linear along transitions.

        The design cross-level's sign follows :meth:`cross_level` (left rail
        top minus right rail top): the outer rail is high, so a left-hand
        curve (κ > 0) has a negative cross-level.  Beyond the line's ends the
        value of its first / last element's end holds.
        """
        s = np.asarray(s, dtype=np.float64)
        c = self.spec.cant_mm / 1000.0
        if c == 0:
            return np.zeros(s.shape)
        els = self.alignment.elements
        starts = np.concatenate([[0.0], np.cumsum([e.length_m for e in els])])

        def cl(k: float) -> float:
            return -c * float(np.sign(k))

        j = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(els) - 1)
        c0 = np.array([cl(e.curvature_start) for e in els])
        c1 = np.array([cl(e.curvature_end) for e in els])
        lens = np.array([e.length_m for e in els])
        u = np.clip((s - starts[j]) / lens[j], 0.0, 1.0)
        return c0[j] + (c1[j] - c0[j]) * u

    def rail_top_dz(self, track: int, side: str, s: NDArray) -> FloatArray:
        """Height (metres) of a rail top above the design's top-of-rail level at chainages ``s``.

        Cant (±½ about the track's centre line), twist and level faults and
        vertical track shifts.
        """
        s = np.asarray(s, dtype=np.float64)
        sign = 1.0 if side == "left" else -1.0
        out = 0.5 * sign * self.design_cant(s)
        for f in self.spec.geometry_faults:
            if f.track != track:
                continue
            if f.kind == "level" and f.rail in ("both", side):
                out = out + f.bump(s)
            elif f.kind == "twist" and (f.rail == side or (f.rail == "both" and side == "left")):
                out = out + sign * f.bump(s)  # the left rail rises, the right one drops: cross-level +amplitude
        return out + self.track_dz(track, s)

    def track_dz(self, track: int, s: NDArray) -> FloatArray:
        """Vertical move (metres) of a whole track from vertical track shifts."""
        s = np.asarray(s, dtype=np.float64)
        out = np.zeros(s.shape)
        for sh in self.spec.track_shifts:
            if sh.track == track and sh.vertical_mm:
                out += sh.profile(s) * (sh.vertical_mm / 1000.0)
        return out

    def cross_level(self, track: int, s: NDArray) -> FloatArray:
        """Cross-level (metres): z(left rail top) − z(right rail top); design cant plus twist (and one-rail level) faults."""
        return self.rail_top_dz(track, "left", s) - self.rail_top_dz(track, "right", s)

    def centre_offset(self, track: int, s: NDArray) -> FloatArray:
        """Lateral offset of a track's centre line at chainages ``s`` (alignment faults of both rails, lateral shifts)."""
        s = np.asarray(s, dtype=np.float64)
        c = self.track_offsets[track]
        if not self._has_lateral:
            return np.full(s.shape, c)
        return c + self.track_lateral(track, s)

    def centre_dz(self, track: int, s: NDArray) -> FloatArray:
        """Height of a track's centre line above the design top of rail: the mean of its two rail tops."""
        return 0.5 * (self.rail_top_dz(track, "left", s) + self.rail_top_dz(track, "right", s))

    def track_curvature(self, track: int, s: NDArray) -> FloatArray:
        """Horizontal curvature (1/m, + left) of a track's design centre line at chainages ``s``."""
        k = self.alignment.curvature(s)
        return k / (1.0 - k * self.track_offsets[track])

    def _profile(self) -> tuple[FloatArray, FloatArray]:
        """Cross-section knots ``(d, z)`` (z relative to top of rail), outermost flat."""
        sp = self.spec
        half = 0.5 * sp.sleeper_length_m + sp.shoulder_m
        lo = min(self.track_offsets) - half
        hi = max(self.track_offsets) + half
        zc = self.ballast_z
        zs = zc - sp.ballast_depth_m
        run = sp.ballast_depth_m * sp.ballast_slope
        zf = zs - sp.field_drop_m
        frun = sp.field_drop_m * sp.field_slope
        far = 1.0e4
        d = [lo - run - sp.cess_width_m - frun - far, lo - run - sp.cess_width_m - frun, lo - run - sp.cess_width_m,
             lo - run, lo, hi, hi + run, hi + run + sp.cess_width_m, hi + run + sp.cess_width_m + frun,
             hi + run + sp.cess_width_m + frun + far]
        z = [zf, zf, zs, zs, zc, zc, zs, zs, zf, zf]
        return np.array(d), np.array(z)

    def ground_z(self, d: NDArray) -> NDArray:
        """Ground height (relative to top of rail) of the cross-section at offsets ``d``, sleepers excluded."""
        return np.interp(d, self.profile_d, self.profile_z)

    def sleeper_index(self, s: NDArray) -> NDArray:
        """Index of the sleeper nearest to chainage ``s`` (sleeper k is centred at ``k × pitch``)."""
        return np.rint(np.asarray(s) / self.spec.sleeper_pitch_m).astype(np.int64)

    # ---------------------------------------------------------------- objects
    def _masts(self) -> tuple[Mast, ...]:
        sp = self.spec
        al = self.alignment
        sides = ["left", "right"] if sp.mast_side == "both" else [sp.mast_side]
        out = []
        for side in sides:
            sign = 1.0 if side == "left" else -1.0
            edge = max(self.track_offsets) if side == "left" else min(self.track_offsets)
            d = edge + sign * sp.mast_offset_m
            for s in np.arange(sp.mast_spacing_m * 0.5, al.length_m, sp.mast_spacing_m):
                p = al.offset_points(np.array([s]), d)[0]
                base = p[2] + float(self.ground_z(np.array([d]))[0])
                out.append(Mast(float(s), float(d), float(p[0]), float(p[1]), base, p[2] + sp.mast_height_m))
        return tuple(out)

    def target_plate_size(self) -> float:
        """Side of the whole target plate (black square plus a one-module white border)."""
        import cv2.aruco as aruco

        dic = aruco.getPredefinedDictionary(getattr(aruco, self.spec.target_dictionary))
        modules = dic.markerSize + 2
        return self.spec.target_size_m * (modules + 2) / modules

    def _targets(self) -> tuple[Target, ...]:
        import cv2.aruco as aruco

        sp = self.spec
        if not hasattr(aruco, sp.target_dictionary):
            raise ParameterError(f"world target_dictionary={sp.target_dictionary!r} is not an OpenCV ArUco dictionary")
        dic = aruco.getPredefinedDictionary(getattr(aruco, sp.target_dictionary))
        n_ids = int(dic.bytesList.shape[0])
        al = self.alignment
        rng = np.random.default_rng([self.rng_seed, 7])
        chain = np.arange(sp.target_start_m, al.length_m - 1.0, sp.target_spacing_m)
        if len(chain) > n_ids:
            raise ParameterError(
                f"world needs {len(chain)} targets but {sp.target_dictionary} has only {n_ids} ids",
                hint="increase target_spacing_m or shorten the line",
            )
        plate = self.target_plate_size()
        out = []
        half = 0.5 * sp.target_size_m
        for k, s in enumerate(chain):
            side = 1.0 if k % 2 == 0 else -1.0
            d = side * sp.target_offset_m
            if self.spec.second_track == ("left" if side > 0 else "right"):
                d = 0.5 * self.track_offsets[1]  # on the ballast between the tracks
            d += float(rng.uniform(-0.05, 0.05))
            s = float(s + rng.uniform(-0.2, 0.2))
            ground = float(max(self.ground_z(np.array([d - plate / 2, d, d + plate / 2]))))
            c = al.offset_points(np.array([s]), d, ground + 0.005)[0]
            th = float(al.heading(s)) + float(rng.uniform(-0.05, 0.05))
            t = np.array([math.cos(th), math.sin(th), 0.0])
            nrm = np.array([-math.sin(th), math.cos(th), 0.0])
            corners = np.array([c + half * (t + nrm), c + half * (t - nrm), c + half * (-t - nrm), c + half * (-t + nrm)])
            out.append(Target(k % n_ids, s, d, (float(c[0]), float(c[1]), float(c[2])), corners, th))
        return tuple(out)

    # ---------------------------------------------------------------- truth
    def chainages(self, step_m: float = 0.5) -> FloatArray:
        """Chainages from 0 to the line length at ``step_m``."""
        if not step_m > 0:
            raise ParameterError(f"step_m={step_m} must be positive")
        n = int(math.floor(self.alignment.length_m / step_m)) + 1
        return step_m * np.arange(n, dtype=np.float64)

    def rail_lines(self, step_m: float = 0.5) -> dict[tuple[int, str], FloatArray]:
        """Truth rail-head centre lines (top of head), ``{(track, side): (N, 3) e, n, h}``."""
        s = self.chainages(step_m)
        return {
            (k, side): self.alignment.offset_points(s, self.rail_offset(k, side, s), self._dz(k, side, s))
            for k in range(len(self.track_offsets))
            for side in ("left", "right")
        }

    def _dz(self, track: int, side: str, s: FloatArray) -> FloatArray | float:
        # The design's exact 0.0 when nothing moves a rail top (the truth stays byte-identical).
        return self.rail_top_dz(track, side, s) if self.has_heights else 0.0

    def running_edge_offset(self, track: int, side: str, s: NDArray) -> NDArray:
        """Lateral offset of the running edge (inner gauge face) of a rail."""
        c = self.track_offsets[track]
        sign = 1.0 if side == "left" else -1.0
        d = c + sign * (0.5 * self.spec.gauge_m + self.defect_shift(track, side, s))
        if self._has_lateral:
            d = d + self.rail_lateral(track, side, s).astype(d.dtype, copy=False)
        return d

    def running_edges(self, step_m: float = 0.5) -> dict[tuple[int, str], FloatArray]:
        """Truth running edges (inner face, 14 mm below top of rail), ``{(track, side): (N, 3)}``."""
        s = self.chainages(step_m)
        z = -self.spec.gauge_point_depth_m
        return {
            (k, side): self.alignment.offset_points(s, self.running_edge_offset(k, side, s), z + self._dz(k, side, s))
            for k in range(len(self.track_offsets))
            for side in ("left", "right")
        }

    def centerlines(self, step_m: float = 0.5) -> dict[int, FloatArray]:
        """Truth track centre lines at top-of-rail level (the mean of the two rail tops), ``{track: (N, 3)}``."""
        s = self.chainages(step_m)
        if not (self._has_lateral or self.has_heights):
            return {k: self.alignment.offset_points(s, c, 0.0) for k, c in enumerate(self.track_offsets)}
        return {
            k: self.alignment.offset_points(s, self.centre_offset(k, s), self.centre_dz(k, s))
            for k in range(len(self.track_offsets))
        }

    def geometry_rows(self, step_m: float = 0.25) -> list[list[str]]:
        """Rows of the truth ``geometry.csv`` (see :data:`GEOMETRY_COLUMNS`), every ``step_m`` per track."""
        s = self.chainages(step_m)
        rows: list[list[str]] = []
        nominal = self.rail_offset_nominal
        for k, c in enumerate(self.track_offsets):
            lat_l = self.rail_offset(k, "left", s) - (c + nominal)
            lat_r = self.rail_offset(k, "right", s) - (c - nominal)
            dz_l = self.rail_top_dz(k, "left", s)
            dz_r = self.rail_top_dz(k, "right", s)
            curv = 1000.0 * self.track_curvature(k, s)
            rows += [
                [str(k), f"{si:.3f}", f"{1000 * (zl - zr):.3f}", f"{1000 * ll:.3f}", f"{1000 * lr:.3f}",
                 f"{1000 * zl:.3f}", f"{1000 * zr:.3f}", f"{ci:.5f}"]
                for si, ll, lr, zl, zr, ci in zip(s, lat_l, lat_r, dz_l, dz_r, curv, strict=True)
            ]
        return rows

    def gauge_profile(self, track: int = 0, step_m: float = 0.25) -> tuple[FloatArray, FloatArray]:
        """Truth gauge along the line: ``(chainage_m, gauge_mm)`` (running-edge distance)."""
        s = self.chainages(step_m)
        g = self.running_edge_offset(track, "left", s) - self.running_edge_offset(track, "right", s)
        return s, g * 1000.0

    def target_centers(self) -> FloatArray:
        """``(K, 3)`` surveyed target centres (e, n, h)."""
        return np.array([t.center for t in self.targets]).reshape(-1, 3)

    def target_corners(self) -> FloatArray:
        """``(K, 4, 3)`` world corners of the black squares, OpenCV order."""
        return np.array([t.corners for t in self.targets]).reshape(-1, 4, 3)

    def target_ids(self) -> NDArray[np.int64]:
        """Marker ids of the targets, in the order of :meth:`target_centers`."""
        return np.array([t.id for t in self.targets], dtype=np.int64)


def world_spec_from_dict(data: dict[str, object]) -> WorldSpec:
    """Rebuild a :class:`WorldSpec` from its JSON form (``truth/world.json``'s ``world``).

    Raises
    ------
    ParameterError
        When a key is not a world parameter.
    """
    from dataclasses import fields

    names = {f.name for f in fields(WorldSpec)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ParameterError(f"world.json: unknown world parameter(s) {', '.join(unknown)}")
    kw: dict[str, Any] = dict(data)
    if isinstance(kw.get("alignment"), dict):
        a = dict(kw["alignment"])
        if "origin" in a:
            a["origin"] = tuple(a["origin"])
        kw["alignment"] = AlignmentSpec(**a)
    kw["gauge_defects"] = tuple(GaugeDefect(**g) if isinstance(g, dict) else g for g in kw.get("gauge_defects", ()))
    kw["geometry_faults"] = as_faults(kw.get("geometry_faults", ()))
    kw["track_shifts"] = as_shifts(kw.get("track_shifts", ()))
    return WorldSpec(**kw)


def as_faults(items: Any) -> tuple[GeometryFault, ...]:
    """Geometry faults from dataclasses or their JSON dicts."""
    return tuple(GeometryFault(**f) if isinstance(f, dict) else f for f in (items or ()))


def as_shifts(items: Any) -> tuple[TrackShift, ...]:
    """Track shifts from dataclasses or their JSON dicts."""
    return tuple(TrackShift(**f) if isinstance(f, dict) else f for f in (items or ()))
