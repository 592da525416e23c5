"""Horizontal and vertical alignment of a synthetic railway line.

The horizontal alignment is a chain of elements whose curvature is piecewise
linear in chainage ``s``: straights (κ = 0), clothoid transitions (κ linear in
``s``) and circular curves (κ = ±1/R).  Positive curvature turns LEFT
(counter-clockwise seen from above).  The vertical profile is a constant grade.

Coordinates are projected metres ``(e, n, h)``.  Headings are *mathematical*
angles ``θ`` (radians, from East, counter-clockwise); :meth:`Alignment.azimuth_deg`
gives the surveyor's azimuth (degrees from North, clockwise).  The left normal
is ``(-sin θ, cos θ)``; the lateral offset ``d`` of a point is positive to the
LEFT of the direction of increasing chainage.

Heading is integrated analytically (it is quadratic in ``s`` inside each
element); positions are integrated with Simpson's rule on a dense grid and
evaluated between grid points with a second-order Taylor step, which is exact
to far below a micrometre for the curvatures used here.

The inverse map ``(e, n) → (s, d)`` is provided by :class:`LocalFrame`, which
takes a window of the alignment around a station, expresses it in a frame
aligned with the heading there (where the alignment is a single-valued
function ``y = f(x)``), starts from that function and refines with Newton steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from railsight.errors import ParameterError

FloatArray = NDArray[np.float64]

#: Smallest radius the simulator accepts (metres).
MIN_RADIUS_M = 100.0


@dataclass(frozen=True)
class Element:
    """One alignment element with curvature varying linearly along it.

    Attributes
    ----------
    kind
        ``"straight"``, ``"clothoid"`` or ``"arc"`` (informative only).
    length_m
        Length along the chainage.
    curvature_start, curvature_end
        Curvature (1/m, positive = left turn) at the start and end.
    """

    kind: str
    length_m: float
    curvature_start: float
    curvature_end: float


@dataclass(frozen=True)
class AlignmentSpec:
    """Parameters of the standard test alignment: straight, transition, curve, transition, straight.

    Attributes
    ----------
    length_m
        Total length of the line.
    radius_m
        Radius of the circular curve (≥ 100 m); ``None`` or ``inf`` gives a straight line.
    turn
        ``"left"`` or ``"right"``.
    transition_m
        Length of each clothoid transition.
    curve_length_m
        Length of the circular arc; ``None`` picks about a third of the line.
    lead_in_m
        Length of the first straight; ``None`` picks about a fifth of the line.
    origin
        ``(e0, n0, h0)`` of chainage 0 (top of rail, projected CRS metres).
    azimuth_deg
        Azimuth (from North, clockwise) of the first straight.
    grade
        Constant vertical grade (rise over run, e.g. 0.002 = 2 ‰).
    """

    length_m: float = 1000.0
    radius_m: float | None = 600.0
    turn: str = "left"
    transition_m: float = 60.0
    curve_length_m: float | None = None
    lead_in_m: float | None = None
    origin: tuple[float, float, float] = (330000.0, 3330000.0, 20.0)
    azimuth_deg: float = 20.0
    grade: float = 0.002


def elements_from_spec(spec: AlignmentSpec) -> list[Element]:
    """Build the element chain of an :class:`AlignmentSpec`, validating it.

    Raises
    ------
    ParameterError
        When the radius is below 100 m, the turn is unknown, or the elements
        do not fit into ``length_m``.
    """
    if not (spec.length_m > 0 and math.isfinite(spec.length_m)):
        raise ParameterError(f"alignment length_m={spec.length_m} must be a positive number of metres")
    if spec.turn not in ("left", "right"):
        raise ParameterError(f"alignment turn={spec.turn!r} must be 'left' or 'right'")
    if not abs(spec.grade) < 0.05:
        raise ParameterError(f"alignment grade={spec.grade} must be gentle (|grade| < 0.05)")
    radius = spec.radius_m
    if radius is None or math.isinf(radius):
        return [Element("straight", float(spec.length_m), 0.0, 0.0)]
    if not radius >= MIN_RADIUS_M:
        raise ParameterError(
            f"alignment radius_m={radius} is below the minimum of {MIN_RADIUS_M:.0f} m",
            hint="use a radius of 300 m or more for a main line",
        )
    if spec.transition_m < 0:
        raise ParameterError(f"alignment transition_m={spec.transition_m} must be ≥ 0")
    k = (1.0 if spec.turn == "left" else -1.0) / radius
    lead = spec.lead_in_m if spec.lead_in_m is not None else 0.2 * spec.length_m
    arc = spec.curve_length_m if spec.curve_length_m is not None else spec.length_m / 3.0
    tail = spec.length_m - lead - arc - 2.0 * spec.transition_m
    if lead < 0 or arc <= 0 or tail < 0:
        raise ParameterError(
            f"alignment elements (lead-in {lead:.1f} m, 2 × transition {spec.transition_m:.1f} m, "
            f"curve {arc:.1f} m) do not fit into length_m={spec.length_m}",
            hint="lengthen the line or shorten the curve / transitions",
        )
    out = [Element("straight", lead, 0.0, 0.0)]
    if spec.transition_m > 0:
        out.append(Element("clothoid", spec.transition_m, 0.0, k))
    out.append(Element("arc", arc, k, k))
    if spec.transition_m > 0:
        out.append(Element("clothoid", spec.transition_m, k, 0.0))
    out.append(Element("straight", tail, 0.0, 0.0))
    return [e for e in out if e.length_m > 0]


class Alignment:
    """A densely sampled alignment with analytic heading and curvature.

    Parameters
    ----------
    elements
        The chain of elements from chainage 0.
    origin
        ``(e0, n0, h0)`` at chainage 0.
    azimuth_deg
        Initial azimuth (degrees from North, clockwise).
    grade
        Constant vertical grade.
    step_m
        Sampling step of the dense arrays.
    extend_m
        The line is extended by straights of this length before 0 and after
        the end, so that views near the ends still see track.
    """

    def __init__(
        self,
        elements: list[Element],
        origin: tuple[float, float, float] = (330000.0, 3330000.0, 20.0),
        azimuth_deg: float = 0.0,
        grade: float = 0.0,
        step_m: float = 0.25,
        extend_m: float = 400.0,
    ) -> None:
        if not elements:
            raise ParameterError("alignment needs at least one element")
        for el in elements:
            if not el.length_m > 0:
                raise ParameterError(f"alignment element {el.kind} has length_m={el.length_m}; must be > 0")
            for kk in (el.curvature_start, el.curvature_end):
                if kk != 0 and 1.0 / abs(kk) < MIN_RADIUS_M - 1e-9:
                    raise ParameterError(
                        f"alignment element {el.kind} has radius_m={1.0 / abs(kk):.1f}, "
                        f"below the minimum of {MIN_RADIUS_M:.0f} m"
                    )
        self.elements = list(elements)
        self.origin = tuple(float(v) for v in origin)
        self.grade = float(grade)
        self.step_m = float(step_m)
        self.length_m = float(sum(e.length_m for e in elements))
        theta0 = math.radians(90.0 - azimuth_deg)
        # Element table including the virtual extensions (straights) on both ends.
        ext = float(extend_m)
        starts = [-ext]
        lengths = [ext]
        k0s = [0.0]
        rates = [0.0]
        s = 0.0
        for el in elements:
            starts.append(s)
            lengths.append(el.length_m)
            k0s.append(el.curvature_start)
            rates.append((el.curvature_end - el.curvature_start) / el.length_m)
            s += el.length_m
        starts.append(s)
        lengths.append(ext)
        k0s.append(elements[-1].curvature_end)
        rates.append(0.0)
        if elements[-1].curvature_end != 0.0:
            k0s[-1] = elements[-1].curvature_end  # extension continues the last curvature
        self._starts = np.array(starts)
        self._k0 = np.array(k0s)
        self._rate = np.array(rates)
        lens = np.array(lengths)
        # Heading at element starts, from analytic integrals (θ is quadratic inside an element).
        dtheta = self._k0 * lens + 0.5 * self._rate * lens**2
        th = np.concatenate([[0.0], np.cumsum(dtheta)[:-1]])
        idx0 = 1  # element at chainage 0
        self._theta_start = th - th[idx0] + theta0
        self.s_min = -ext
        self.s_max = s + ext
        # Dense arrays.
        n = int(math.ceil((self.s_max - self.s_min) / self.step_m)) + 1
        self.s = self.s_min + self.step_m * np.arange(n)
        self.theta = self.heading(self.s)
        self.kappa = self.curvature(self.s)
        mid = self.s[:-1] + 0.5 * self.step_m
        tm = self.heading(mid)
        # Simpson's rule per step: (cos θ_i + 4 cos θ_mid + cos θ_{i+1}) h / 6.
        de = (np.cos(self.theta[:-1]) + 4.0 * np.cos(tm) + np.cos(self.theta[1:])) * self.step_m / 6.0
        dn = (np.sin(self.theta[:-1]) + 4.0 * np.sin(tm) + np.sin(self.theta[1:])) * self.step_m / 6.0
        e = np.concatenate([[0.0], np.cumsum(de)])
        nn = np.concatenate([[0.0], np.cumsum(dn)])
        i0 = int(round((0.0 - self.s_min) / self.step_m))
        self.e = e - e[i0] + self.origin[0]
        self.n = nn - nn[i0] + self.origin[1]

    # ------------------------------------------------------------------ analytic
    def _element_index(self, s: FloatArray) -> NDArray[np.intp]:
        return np.clip(np.searchsorted(self._starts, s, side="right") - 1, 0, len(self._starts) - 1)

    def heading(self, s: ArrayLike) -> FloatArray:
        """Mathematical heading θ (radians from East, counter-clockwise) at chainage ``s``."""
        s = np.asarray(s, dtype=np.float64)
        j = self._element_index(s)
        ds = s - self._starts[j]
        return self._theta_start[j] + self._k0[j] * ds + 0.5 * self._rate[j] * ds * ds

    def curvature(self, s: ArrayLike) -> FloatArray:
        """Curvature κ (1/m, positive = left turn) at chainage ``s``."""
        s = np.asarray(s, dtype=np.float64)
        j = self._element_index(s)
        return self._k0[j] + self._rate[j] * (s - self._starts[j])

    def azimuth_deg(self, s: ArrayLike) -> FloatArray:
        """Azimuth (degrees from North, clockwise, in [0, 360)) at chainage ``s``."""
        return np.mod(90.0 - np.degrees(self.heading(s)), 360.0)

    def height(self, s: ArrayLike) -> FloatArray:
        """Top-of-rail height at chainage ``s`` (constant grade)."""
        return self.origin[2] + self.grade * np.asarray(s, dtype=np.float64)

    # ------------------------------------------------------------------ sampled
    def position(self, s: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Return ``(e, n, h)`` of the centre line (top of rail) at chainage ``s``.

        Parameters
        ----------
        s
            Chainage(s) in metres, within ``[s_min, s_max]``.
        """
        s = np.asarray(s, dtype=np.float64)
        i = np.clip(np.rint((s - self.s_min) / self.step_m).astype(np.intp), 0, len(self.s) - 1)
        ds = s - self.s[i]
        th = self.theta[i]
        c, sn = np.cos(th), np.sin(th)
        half = 0.5 * self.kappa[i] * ds * ds
        e = self.e[i] + ds * c - half * sn
        n = self.n[i] + ds * sn + half * c
        return e, n, self.height(s)

    def tangent(self, s: ArrayLike) -> FloatArray:
        """Unit horizontal tangents ``(..., 2)`` (east, north) at chainage ``s``."""
        th = self.heading(s)
        return np.stack([np.cos(th), np.sin(th)], axis=-1)

    def normal(self, s: ArrayLike) -> FloatArray:
        """Unit horizontal LEFT normals ``(..., 2)`` (east, north) at chainage ``s``."""
        th = self.heading(s)
        return np.stack([-np.sin(th), np.cos(th)], axis=-1)

    def offset_points(self, s: ArrayLike, d: ArrayLike, dh: ArrayLike = 0.0) -> FloatArray:
        """World points ``(N, 3)`` at chainage ``s``, lateral offset ``d`` (left +) and height ``dh`` above top of rail."""
        s = np.asarray(s, dtype=np.float64)
        e, n, h = self.position(s)
        th = self.heading(s)
        d = np.broadcast_to(np.asarray(d, dtype=np.float64), s.shape)
        dh = np.broadcast_to(np.asarray(dh, dtype=np.float64), s.shape)
        return np.stack([e - d * np.sin(th), n + d * np.cos(th), h + dh], axis=-1).reshape(-1, 3)

    def local_frame(self, s_station: float, behind_m: float = 30.0, ahead_m: float = 400.0) -> LocalFrame:
        """Return a :class:`LocalFrame` for fast ``(e, n) → (s, d)`` near ``s_station``."""
        return LocalFrame(self, s_station, behind_m, ahead_m)

    def to_track(self, e: ArrayLike, n: ArrayLike, s_hint: float, iterations: int = 3) -> tuple[FloatArray, FloatArray]:
        """Convert world ``(e, n)`` near station ``s_hint`` to track coordinates ``(s, d)``.

        Parameters
        ----------
        e, n
            World coordinates.
        s_hint
            A chainage near the points (within a few hundred metres ahead / tens behind).
        iterations
            Newton refinements.
        """
        lf = self.local_frame(s_hint)
        x, y = lf.to_local(np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64))
        s, d, *_ = lf.track_coords(x, y, iterations=iterations)
        return s + lf.s0, d


class LocalFrame:
    """A horizontal frame aligned with the track at a station, for fast inverse mapping.

    Local axes: ``x`` forward along the tangent at the station, ``y`` to the
    left, ``z`` up (world ``h`` minus ``h`` at the station).  Within the window
    the alignment is a single-valued ``y = f(x)`` (heading changes are far below
    90° for R ≥ 100 m over a few hundred metres), which gives a first guess of
    the foot point for any point; Newton steps on the dense arrays refine it.
    Arrays are float32-friendly: local coordinates are small numbers.

    Parameters
    ----------
    alignment
        The alignment.
    s_station
        Chainage of the frame origin.
    behind_m, ahead_m
        Window of chainage kept around the station.
    """

    def __init__(self, alignment: Alignment, s_station: float, behind_m: float = 30.0, ahead_m: float = 400.0) -> None:
        al = alignment
        self.alignment = al
        self.s0 = float(s_station)
        e0, n0, h0 = (float(v[()]) for v in al.position(self.s0))
        th0 = float(al.heading(self.s0))
        self.origin = (e0, n0, h0)
        self.theta0 = th0
        self.c0, self.s0sin = math.cos(th0), math.sin(th0)
        lo = max(al.s_min, self.s0 - behind_m)
        hi = min(al.s_max, self.s0 + ahead_m)
        i0 = int(math.floor((lo - al.s_min) / al.step_m))
        i1 = int(math.ceil((hi - al.s_min) / al.step_m)) + 1
        i1 = min(i1, len(al.s))
        sl = slice(i0, i1)
        self.h = al.step_m
        self.ws0 = float(al.s[i0] - self.s0)  # window start, relative chainage
        de = al.e[sl] - e0
        dn = al.n[sl] - n0
        self.px = (de * self.c0 + dn * self.s0sin).astype(np.float64)
        self.py = (-de * self.s0sin + dn * self.c0).astype(np.float64)
        phi = al.theta[sl] - th0
        self.tx = np.cos(phi)
        self.ty = np.sin(phi)
        self.k = al.kappa[sl].copy()
        self.straight = bool(np.all(self.k == 0.0)) and abs(phi).max() < 1e-12
        if np.any(np.diff(self.px) <= 0):
            raise ParameterError("alignment window turns by 90° or more; the local frame cannot represent it")
        # Uniform-x table of the lateral function and heading for the first guess.
        self.dx = self.h
        self.x0 = float(self.px[0])
        nx = int((self.px[-1] - self.x0) / self.dx)
        xg = self.x0 + self.dx * np.arange(nx + 1)
        srel = self.ws0 + self.h * np.arange(len(self.px))
        self.g_s = np.interp(xg, self.px, srel)
        self.g_f = np.interp(xg, self.px, self.py)
        gphi = np.interp(xg, self.px, phi)
        self.g_sin = np.sin(gphi)
        self.g_cos = np.cos(gphi)
        self.x_max = float(xg[-1])

    def _tables(self, dt: np.dtype) -> dict[str, NDArray]:
        cache = self.__dict__.setdefault("_cache", {})
        if dt not in cache:
            cache[dt] = {
                "gs": self.g_s.astype(dt), "gf": self.g_f.astype(dt), "gsin": self.g_sin.astype(dt),
                "gcos": self.g_cos.astype(dt), "px": self.px.astype(dt), "py": self.py.astype(dt),
                "tx": self.tx.astype(dt), "ty": self.ty.astype(dt), "k": self.k.astype(dt),
            }
        return cache[dt]

    def to_local(self, e: ArrayLike, n: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """World ``(e, n)`` to local ``(x, y)``."""
        de = np.asarray(e, dtype=np.float64) - self.origin[0]
        dn = np.asarray(n, dtype=np.float64) - self.origin[1]
        return de * self.c0 + dn * self.s0sin, -de * self.s0sin + dn * self.c0

    def local_to_world_dir(self) -> FloatArray:
        """3×3 matrix whose rows are the local x, y, z axes expressed in world (e, n, h)."""
        return np.array([[self.c0, self.s0sin, 0.0], [-self.s0sin, self.c0, 0.0], [0.0, 0.0, 1.0]])

    def track_coords(
        self, x: NDArray, y: NDArray, iterations: int = 1
    ) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
        """Local ``(x, y)`` to track coordinates.

        Parameters
        ----------
        x, y
            Local coordinates (any float dtype; float32 keeps it fast).
        iterations
            Newton refinements after the first guess (1 gives sub-millimetre
            ``d`` within ~20 m of the line; more for the exact inverse).

        Returns
        -------
        s_rel
            Chainage relative to the station (``s - s_station``).
        d
            Lateral offset (left positive).
        tx, ty
            Unit tangent at the foot point, in local axes.
        k
            Curvature at the foot point.
        """
        dt = np.dtype(x.dtype) if np.issubdtype(x.dtype, np.floating) else np.dtype(np.float64)
        tabs = self._tables(dt)
        gs, gf, gsin, gcos = tabs["gs"], tabs["gf"], tabs["gsin"], tabs["gcos"]
        one = dt.type(1.0)
        # Keep every operation in ``dt`` (float32 - int32 would promote to float64).
        xf = np.clip((x - dt.type(self.x0)) * dt.type(1.0 / self.dx), 0, len(self.g_s) - 1.001)
        ig = xf.astype(np.intp)
        fr = xf - ig.astype(dt)
        g0 = np.take(gs, ig)
        s0 = g0 + fr * (np.take(gs, ig + 1) - g0)
        f0 = np.take(gf, ig)
        f0 += fr * (np.take(gf, ig + 1) - f0)
        off = y - f0
        s = s0 + off * np.take(gsin, ig)
        d = off * np.take(gcos, ig)
        if self.straight:
            return s, d, np.ones_like(x), np.zeros_like(x), np.zeros_like(x)
        px, py, tx, ty, kk = tabs["px"], tabs["py"], tabs["tx"], tabs["ty"], tabs["k"]
        n = len(px)
        ws0, inv_h, h = dt.type(self.ws0), dt.type(1.0 / self.h), dt.type(self.h)
        half_ = dt.type(0.5)
        for _ in range(max(1, iterations)):
            fi = np.clip((s - ws0) * inv_h + half_, 0, n - 1)
            i = fi.astype(np.intp)  # intp indices: np.take converts anything else
            ds = s - (ws0 + h * i.astype(dt))
            txi = np.take(tx, i)
            tyi = np.take(ty, i)
            ki = np.take(kk, i)
            half = half_ * ki * ds * ds
            qx = x - (np.take(px, i) + ds * txi - half * tyi)
            qy = y - (np.take(py, i) + ds * tyi + half * txi)
            # Tangent at s (first order): t + κ ds n.
            kd = ki * ds
            ctx = txi - kd * tyi
            cty = tyi + kd * txi
            along = qx * ctx + qy * cty
            d = qy * ctx - qx * cty
            s = s + along / (one - ki * d)
        fi = np.clip((s - ws0) * inv_h + half_, 0, n - 1)
        i = fi.astype(np.intp)  # intp indices: np.take converts anything else
        ds = s - (ws0 + h * i.astype(dt))
        txi = np.take(tx, i)
        tyi = np.take(ty, i)
        ki = np.take(kk, i)
        return s, d, txi - ki * ds * tyi, tyi + ki * ds * txi, ki
