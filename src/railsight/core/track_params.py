"""The parameters of the rail chain (:mod:`railsight.core.rails`) and the track measures (:mod:`railsight.core.track`).

Small frozen dataclasses, each holding only what its functions read, so that
core/ needs no configuration: the ``detect`` stage builds them from its
settings section in one place (``railsight.stages.detect.track_params``).
Lengths are in metres unless the name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class HoughParams:
    """The per-window chain after Canny (:func:`railsight.core.rails.window_segments`).

    Attributes
    ----------
    rail_head_width_m
        Width ``t`` of a rail head seen from above (eq. 7's thickness).
    hough_votes
        Hough threshold as a fraction of the window side (votes per pixel of side).
    hough_theta_deg
        Angular step of the Hough accumulator.
    hough_max_lines
        Strongest lines kept per Hough transform.
    slope_tolerance_deg
        Lines (and edge gradients) kept within this of the track direction.
    dilate_px, dilate_iterations
        Kernel side and passes of the dilation before the Hough transform.
    thickness_tolerance_px
        Tolerance on eq. 7's normal distance ``t``.
    partner_ratio
        Share of a line's edge pixels that need a partner edge at ``t``.
    min_segment_m
        Shortest segment kept.
    max_gap_m
        Longest gap in a line's support bridged.
    """

    rail_head_width_m: float
    hough_votes: float
    hough_theta_deg: float
    hough_max_lines: int
    slope_tolerance_deg: float
    dilate_px: int
    dilate_iterations: int
    thickness_tolerance_px: float
    partner_ratio: float
    min_segment_m: float
    max_gap_m: float


@dataclass(frozen=True)
class BootstrapParams:
    """Training labels from rails paired at gauge distance (:func:`railsight.core.rails.bootstrap_labels`).

    Attributes
    ----------
    hough
        The per-window chain run on the top-hat images (its head width and dilation too).
    gauge_mm
        Nominal gauge (running-edge distance).
    head_polarity
        ``auto``, ``bright`` or ``dark``: how the heads differ from what lies beside them.
    window_m, window_overlap
        Side of the Hough windows and their overlap (a fraction of the side).
    pair_tolerance_mm
        Tolerance on the distance of paired heads.
    """

    hough: HoughParams
    gauge_mm: float
    head_polarity: str
    window_m: float
    window_overlap: float
    pair_tolerance_mm: float


@dataclass(frozen=True)
class ChainParams:
    """Joining segments into polylines and pieces into rails (:func:`~railsight.core.track.chain_segments`,
    :func:`~railsight.core.track.link_pieces`).

    Attributes
    ----------
    link_gap_m
        Longest gap along a rail across which two pieces are joined.
    slope_tolerance_deg
        Segments whose directions agree within twice this belong to one rail.
    station_step_m
        Spacing of the polylines' stations.
    min_segment_m
        Shortest polyline kept.
    """

    link_gap_m: float
    slope_tolerance_deg: float
    station_step_m: float
    min_segment_m: float


@dataclass(frozen=True)
class ProfileParams:
    """Measuring a rail head on cross profiles (:func:`~railsight.core.track.refine_rail`,
    :func:`~railsight.core.track.straight_piece`).

    Attributes
    ----------
    rail_head_width_m
        Expected width of the head.
    station_step_m
        Spacing of the cross profiles.
    head_polarity
        ``auto``, ``bright`` or ``dark`` (``auto``: the polarity measuring more stations).
    min_contrast
        Least grey difference between head and background.
    extend_m
        How far a rail is followed beyond its last window.
    max_gap_m
        Longest run of unmeasured stations the walk beyond the ends bridges.
    smooth_m
        Length of the running mean over the stations (0: none).
    """

    rail_head_width_m: float
    station_step_m: float
    head_polarity: str
    min_contrast: float
    extend_m: float
    max_gap_m: float
    smooth_m: float


@dataclass(frozen=True)
class PairParams:
    """Pairing rails into tracks (:func:`~railsight.core.track.pair_rails`).

    Attributes
    ----------
    gauge_mm
        Nominal gauge; head centres lie one gauge plus one head width apart.
    rail_head_width_m
        Width of a rail head.
    pair_tolerance_mm
        Tolerance on the head centres' distance.
    station_step_m
        Spacing of the rails' stations (overlap length per station).
    min_track_m
        Shortest overlap that makes a track.
    """

    gauge_mm: float
    rail_head_width_m: float
    pair_tolerance_mm: float
    station_step_m: float
    min_track_m: float


@dataclass(frozen=True)
class GaugeParams:
    """Gauge points along a track (:func:`~railsight.core.track.track_geometry`).

    Attributes
    ----------
    gauge_step_m
        Spacing of the gauge points along the centre line.
    station_step_m
        Spacing of the rails' stations (how many a gauge point needs).
    """

    gauge_step_m: float
    station_step_m: float


@dataclass(frozen=True)
class TrackParams:
    """Every parameter of the chain and the track measures, one group per step."""

    hough: HoughParams
    bootstrap: BootstrapParams
    chain: ChainParams
    profile: ProfileParams
    pair: PairParams
    gauge: GaugeParams

    def with_head_polarity(self, polarity: str) -> TrackParams:
        """The same parameters with the heads' polarity fixed (``bright`` or ``dark``)."""
        return replace(
            self, bootstrap=replace(self.bootstrap, head_polarity=polarity), profile=replace(self.profile, head_polarity=polarity)
        )
