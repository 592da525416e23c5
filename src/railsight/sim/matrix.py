"""A matrix of drawn campaigns run end to end and scored against their truth.

Each case is :func:`railsight.sim.presets.draw_campaign` of one seed: it is
simulated, then ``railsight init --campaign`` and ``railsight run`` (through
evaluate) run on it as a user would, in a subprocess; the figures of issue 15
are then read from the project and compared with the campaign's ``truth/``.
Used by ``tests/integration/test_campaign_matrix.py`` and
``benchmarks/bench_campaign_matrix.py``.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from railsight.io.products.keyframes import KEYFRAMES_CSV, read_keyframes
from railsight.sim.presets import PRESETS, CampaignSpec, draw_campaign

__all__ = [
    "CaseResult", "FIGURES", "MATRIX_BASE", "MATRIX_SEEDS", "SUITE_BASE", "SUITE_SETTINGS", "case_needs", "run_case",
    "score_project", "worst_rows",
]

#: The matrix's 32 m corridor: test-recon's (straight unless drawn curved, half-resolution video); the
#: suite cuts it further (SUITE_BASE).
MATRIX_BASE = CampaignSpec(**(vars(PRESETS["test-recon"]) | {"preset": "matrix", "length_m": 32.0}))
#: The test matrix: seeds that, drawn on SUITE_BASE (and on MATRIX_BASE), cover every profile, clock, lever-arm
#: case, straight and curved, four dictionaries and four GNSS rates, with short videos (see
#: test_matrix_covers_the_set_ups).
MATRIX_SEEDS: tuple[int, ...] = (1, 2, 5, 6, 8, 14, 15, 40)

#: The suite's corridor (tests/integration/test_campaign_matrix.py): MATRIX_BASE cut to 26 m with 12
#: chessboard photos (seed 1 on 24 m: 115 s CPU, simulation included), and a target every 5 m (the
#: draw's shortest spacing) so that the train drives past at least three GCPs, which the clock and an
#: unknown lever arm need (on 24 m with a drawn 5.1 m spacing only two were passed, and seed 6 stopped).
SUITE_BASE = CampaignSpec(
    **(vars(MATRIX_BASE) | {"preset": "matrix-suite", "length_m": 26.0, "calibration_views": 12, "gcp_spacing_m": 4.0})
)
#: The suite's lighter project settings, as a user in a hurry would set them: the paper's 0.85 overlap
#: (fewer key frames) and half the SIFT features and adjusted tie points.
SUITE_SETTINGS: dict[str, dict[str, Any]] = {
    "keyframes": {"overlap": 0.85},
    "reconstruct": {"max_features": 1000, "adjust_max_points": 1000},
}

#: The issue's figures: (key, limit, larger_is_worse).
FIGURES: tuple[tuple[str, float, bool], ...] = (
    ("rail_rmse_m", 0.02, True),
    ("gauge_rmse_mm", 5.0, True),
    ("abs_gauge_bias_mm", 2.0, True),
    ("completeness", 0.98, False),
    ("false_defects", 0.0, True),
)
#: Extra figures on constant-speed campaigns with GCPs and no creation time.
CLOCK_FIGURES: tuple[tuple[str, float, bool], ...] = (("abs_clock_error_s", 0.005, True), ("checkpoint_rmse_m", 0.03, True))
#: A true gauge deviation larger than this (mm) makes a defect stretch genuine.
TRUE_DEFECT_MM = 3.0
#: A reported stretch this close (m) to a true deviation is not a false one.
DEFECT_MATCH_M = 2.0


@dataclass
class CaseResult:
    """The figures of one campaign of the matrix (None where not computable)."""

    seed: int
    set_up: str
    needs: list[str]
    clock_case: bool
    returncode: int
    error: str = ""
    rail_rmse_m: float | None = None
    gauge_rmse_mm: float | None = None
    gauge_bias_mm: float | None = None
    abs_gauge_bias_mm: float | None = None
    completeness: float | None = None
    false_defects: int | None = None
    defects: int | None = None
    checkpoint_rmse_m: float | None = None
    ortho_edge_rms_gsd: float | None = None
    ortho_edge_mean_mm: float | None = None
    ortho_top_mean_mm: float | None = None
    ortho_gauge_mean_mm: float | None = None
    ortho_gauge_rms_mm: float | None = None
    clock_error_s: float | None = None
    abs_clock_error_s: float | None = None
    seconds: float = 0.0
    failures: list[str] = field(default_factory=list)

    def row(self) -> str:
        """One line for a table."""

        def f(v: float | None, fmt: str) -> str:
            return "-" if v is None else format(v, fmt)

        return (
            f"{self.seed:>5} {self.set_up:<58} rail {f(self.rail_rmse_m, '.4f')} m  gauge {f(self.gauge_rmse_mm, '5.1f')} mm "
            f"bias {f(self.gauge_bias_mm, '+5.1f')} mm  compl {f(self.completeness, '.3f')}  false defects "
            f"{'-' if self.false_defects is None else self.false_defects}/{'-' if self.defects is None else self.defects}  "
            f"cp {f(self.checkpoint_rmse_m, '.3f')} m  ortho edges {f(self.ortho_edge_rms_gsd, '.2f')} GSD "
            f"({f(self.ortho_edge_mean_mm, '+.1f')} mm)  ortho heads: top {f(self.ortho_top_mean_mm, '+.1f')} mm "
            f"gauge {f(self.ortho_gauge_mean_mm, '+.1f')}/{f(self.ortho_gauge_rms_mm, '.1f')} mm  "
            f"clock {f(self.clock_error_s, '+.4f')} s  {self.seconds:4.0f} s"
            + (f"  FAILED: {self.error}" if self.returncode else "")
        )


def describe(spec: CampaignSpec) -> str:
    """A short label of a drawn set-up."""
    profile = "constant" if spec.speed_profile == "cruise" and spec.speed_variation == 0 else spec.speed_profile
    curve = "straight" if spec.radius_m == 0 else f"R{spec.radius_m:.0f}"
    arm = "arm" if spec.lever_arm_measured else "no-arm"
    return (
        f"{profile} {spec.speed_kph:.0f}kph {curve} ctime-{spec.creation_time} {arm} "
        f"{spec.gnss_noise}@{spec.gnss_rate_hz:g}Hz f{spec.focal_scale:.2f} h{spec.camera_height_m:.1f} "
        f"p{spec.camera_pitch_deg:.0f}"
    )


def is_constant_speed(spec: CampaignSpec) -> bool:
    """True for a run at one speed throughout (no speed variation, no stop or start)."""
    return spec.speed_profile == "cruise" and spec.speed_variation == 0


def case_needs(spec: CampaignSpec) -> list[str]:
    """What a drawn campaign lacks, as far as known, to pass; empty when nothing is known to.

    A constant speed on a straight line with no creation time in the video
    leaves ingest no source for the clock offset (the speed does not vary,
    there is no curve for the heading rate, the train neither stops nor
    starts, and there is no GoPro GPS time).  Ingest then goes on with a
    provisional clock that reconstruct fits to the GCPs, which needs at least
    three control points along the track; with fewer the run stops and says
    so.  Whether a case that needs nothing meets the figures is what the
    matrix measures.
    """
    needs = []
    if is_constant_speed(spec) and spec.creation_time == "absent" and spec.radius_m == 0:
        targets = int(spec.length_m // spec.gcp_spacing_m) + 1
        control = targets - (targets // spec.check_every if spec.check_every > 0 else 0)
        if control < 3:
            needs.append(f"3 control points along the track to fit the clock to (the corridor has {control})")
    return needs


def _truth_defect_spans(truth: Path) -> list[Any]:
    """Lines of the true centre line where the gauge deviates by more than :data:`TRUE_DEFECT_MM`."""
    import shapely

    with (truth / "gauge.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    centre = json.loads((truth / "centerlines.geojson").read_text())["features"]
    spans = []
    for feat in centre:
        track = int(feat["properties"]["track_id"])
        line = shapely.LineString([c[:2] for c in feat["geometry"]["coordinates"]])
        ch = np.array([float(r["chainage_m"]) for r in rows if int(r["track_id"]) == track])
        g = np.array([float(r["gauge_mm"]) for r in rows if int(r["track_id"]) == track])
        nominal = float(np.median(g))
        bad = np.abs(g - nominal) > TRUE_DEFECT_MM
        if not bad.any():
            continue
        # Contiguous runs of deviating chainages, each as a piece of the centre line.
        edges = np.flatnonzero(np.diff(np.r_[0, bad.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            s0 = ch[a] - ch[0]
            s1 = ch[b - 1] - ch[0]
            pts = [line.interpolate(s) for s in np.linspace(s0, s1, 20)]
            spans.append(shapely.LineString(pts))
    return spans


def ortho_edge_offsets(ortho_tif: Path, campaign: Path, search_m: float = 0.06, step_m: float = 0.001) -> np.ndarray:
    """Offsets (m, + outward) of the running edges visible in an ortho from the true ones, every truth vertex.

    The edge is the steepest rise of grey outward (ground to the bright head)
    within ``search_m`` of the true running edge, on the median of nine
    profiles over 0.2 m along the rail, to a fraction of a sample; the same
    measure as the ortho stage's tests.
    """
    import cv2
    import rasterio

    from railsight.io.geojson import read_lines_geojson

    with rasterio.open(ortho_tif) as src:
        data = src.read()
        t = src.transform
    grey = cv2.cvtColor(np.ascontiguousarray(np.moveaxis(data[:3], 0, 2)), cv2.COLOR_RGB2GRAY).astype(np.float32)
    alpha = data[3]

    def sample(e: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = ((e - t.c) / t.a - 0.5).astype(np.float32)
        v = ((n - t.f) / t.e - 0.5).astype(np.float32)
        g = cv2.remap(grey, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
        a = cv2.remap(alpha, u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return g, a

    lines = read_lines_geojson(campaign / "truth" / "edges.geojson")
    centre = {props["track_id"]: c for c, props in read_lines_geojson(campaign / "truth" / "centerlines.geojson")}
    across = np.arange(-search_m - 0.02, search_m + 0.02 + 1e-9, step_m)
    along = np.linspace(-0.1, 0.1, 9)
    win = np.flatnonzero(np.abs(across) <= search_m)
    offsets = []
    for coords, props in lines:
        xy = coords[:, :2]
        tangent = np.gradient(xy, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        c = centre[props["track_id"]][:, :2]
        sign = np.sign(np.sum((xy - c[: len(xy)]) * normal, axis=1))
        out = normal * sign[:, None]
        for k in range(len(xy)):
            pts = xy[k][None, None, :] + along[:, None, None] * tangent[k] + across[None, :, None] * out[k]
            g, a = sample(pts[..., 0], pts[..., 1])
            g[a == 0] = np.nan
            if not np.all(np.isfinite(g[:, win[0] - 1 : win[-1] + 2])):
                continue
            grad = np.gradient(np.median(g, axis=0))
            j = win[int(np.argmax(grad[win]))]
            a0, b0, c0 = grad[j - 1], grad[j], grad[j + 1]
            den = a0 - 2 * b0 + c0
            frac = 0.5 * (a0 - c0) / den if den < 0 else 0.0
            offsets.append(across[j] + step_m * float(np.clip(frac, -0.5, 0.5)))
    return np.asarray(offsets)


def ortho_band_errors(project: Path, campaign: Path) -> dict[str, float] | None:
    """The ortho's rail heads (``ortho.json``'s fitted bands) against the truth, in the ortho's own track axis.

    Returns the mean rail-top height error (mm), the mean and RMS error of
    the gauge between the bands' running edges (mm), over the stations the
    key frames cover; None without an ortho with fitted rails.  Independent
    of how detect reads the image: this is where the ortho puts the heads.
    """
    import pycolmap

    from railsight.core.surface import track_axis
    from railsight.io.geojson import read_lines_geojson

    info_file = project / "ortho" / "ortho.json"
    if not info_file.is_file():
        return None
    info = json.loads(info_file.read_text())
    rails = (info.get("surface") or {}).get("rails")
    if not rails or "left" not in rails:
        return None
    origin = np.asarray(json.loads((project / "reconstruction" / "georef.json").read_text())["origin"], dtype=np.float64)
    order = {name: i for i, name in enumerate(read_keyframes(project / KEYFRAMES_CSV).image.tolist())}
    centres: dict[str, np.ndarray] = {}
    for model in sorted((project / "reconstruction" / "sparse").iterdir()):
        if (model / "images.bin").is_file():
            for img in pycolmap.Reconstruction(str(model)).images.values():
                if img.has_pose and img.name in order and img.name not in centres:
                    centres[img.name] = np.asarray(img.projection_center())
    cen = np.array([centres[k] for k in sorted(centres, key=order.__getitem__)])
    ahead = float((info.get("settings") or {}).get("ahead_m", 6.0))
    axis = track_axis(cen, ahead_m=ahead + 1.0, behind_m=2.0)
    st = np.asarray(rails["stations"], dtype=np.float64)
    s_cam, _ = axis.to_track(cen[:, 0], cen[:, 1])
    inside = (st >= s_cam.min() + 2.0) & (st <= s_cam.max())  # the stretch the key frames look down on
    if inside.sum() < 2:
        return None
    truth: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for coords, props in read_lines_geojson(campaign / "truth" / "edges.geojson"):
        if int(props["track_id"]) != 0:
            continue
        c = coords - origin
        s, d = axis.to_track(c[:, 0], c[:, 1])
        o = np.argsort(s)
        truth[props["side"]] = (np.interp(st, s[o], d[o]), np.interp(st, s[o], c[o, 2]))
    top = np.asarray(rails["top_local_m"], dtype=np.float64)
    left = np.asarray(rails["left"]["running_edge_m"], dtype=np.float64)
    right = np.asarray(rails["right"]["running_edge_m"], dtype=np.float64)
    # Rail tops in truth are the heads' tops; the edges' truth heights lie 14 mm lower (the gauge point).
    rail_top = {c_props["side"]: c for c, c_props in read_lines_geojson(campaign / "truth" / "rails.geojson")
                if int(c_props["track_id"]) == 0}
    c = rail_top["left"] - origin
    s, _ = axis.to_track(c[:, 0], c[:, 1])
    o = np.argsort(s)
    dz = 1000.0 * (top - np.interp(st, s[o], c[o, 2]))[inside]
    dg = 1000.0 * ((left - right) - (truth["left"][0] - truth["right"][0]))[inside]
    return {"ortho_top_mean_mm": float(dz.mean()), "ortho_gauge_mean_mm": float(dg.mean()),
            "ortho_gauge_rms_mm": float(np.sqrt(np.mean(dg**2)))}


def score_project(project: Path, campaign: Path) -> dict[str, Any]:
    """The issue-15 figures of a finished project against its campaign's truth.

    Parameters
    ----------
    project
        A project folder that ``railsight run`` went through (evaluate included).
    campaign
        The simulated campaign it was made from (with ``truth/``).

    Returns
    -------
    dict
        ``rail_rmse_m``, ``gauge_rmse_mm``, ``gauge_bias_mm``, ``completeness``,
        ``checkpoint_rmse_m``, ``ortho_edge_rms_gsd`` and ``ortho_edge_mean_mm`` (running edges
        seen in the ortho against the truth, + outward), ``ortho_top_mean_mm``,
        ``ortho_gauge_mean_mm``, ``ortho_gauge_rms_mm`` (:func:`ortho_band_errors`), ``defects``, ``false_defects``, ``clock_error_s``;
        None where the project has no such output.
    """
    import shapely

    out: dict[str, Any] = {}
    metrics_file = project / "evaluate" / "metrics.json"
    if metrics_file.is_file():
        m = json.loads(metrics_file.read_text())
        rails = ((m.get("truth") or {}).get("rails")) or {}
        out["rail_rmse_m"] = m.get("rail_rmse_m")
        out["gauge_rmse_mm"] = m.get("gauge_rmse_mm")
        out["gauge_bias_mm"] = (rails.get("gauge") or {}).get("mean_mm")
        out["completeness"] = m.get("completeness")
        out["checkpoint_rmse_m"] = m.get("checkpoint_rmse_m")
    ortho_tif = project / "ortho" / "ortho.tif"
    if ortho_tif.is_file():
        off = ortho_edge_offsets(ortho_tif, campaign)
        gsd = json.loads((project / "ortho" / "ortho.json").read_text())["gsd_m"]
        if len(off):
            out["ortho_edge_rms_gsd"] = float(np.sqrt(np.mean(off**2)) / gsd)
            out["ortho_edge_mean_mm"] = float(np.mean(off) * 1000)
    if (project / "reconstruction" / "sparse").is_dir():
        out |= ortho_band_errors(project, campaign) or {}
    gpkg = project / "detect" / "rails.gpkg"
    if gpkg.is_file():
        import pyogrio

        _, _, geoms, _ = pyogrio.raw.read(gpkg, layer="defects")
        found = [shapely.from_wkb(g) for g in geoms if g is not None]
        spans = _truth_defect_spans(campaign / "truth")
        out["defects"] = len(found)
        out["false_defects"] = sum(
            1 for d in found if not any(d.distance(s) <= DEFECT_MATCH_M for s in spans)
        )
    truth_offset = json.loads((campaign / "truth" / "world.json").read_text())["clock_offset_s"]
    offset = None
    georef = project / "reconstruction" / "georef.json"
    if georef.is_file():
        g = json.loads(georef.read_text())
        offset = g.get("clock_offset_s", (g.get("clock") or {}).get("offset_s"))
    if offset is None and (project / "ingest" / "ingest.json").is_file():
        videos = json.loads((project / "ingest" / "ingest.json").read_text()).get("videos") or []
        offset = videos[0].get("clock_offset_s") if videos else None
    out["clock_error_s"] = None if offset is None else float(offset) - float(truth_offset)
    return out


def _railsight(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "railsight", *args], capture_output=True, text=True, timeout=timeout, check=False
    )


def _override_settings(project: Path, overrides: dict[str, dict[str, Any]]) -> None:
    """Set ``section.key`` values in a project's ``railsight.yaml`` (validated, written to a temporary name first)."""
    import yaml

    from railsight.config import CONFIG_FILENAME, settings_from_mapping, settings_to_yaml

    path = project / CONFIG_FILENAME
    data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    for section, values in overrides.items():
        data.setdefault(section, {}).update(values)
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text(settings_to_yaml(settings_from_mapping(data, source=str(path))), encoding="utf-8")
    tmp.replace(path)


def run_case(
    seed: int, base: CampaignSpec | str, workdir: Path, timeout_s: float = 1800.0,
    settings: dict[str, dict[str, Any]] | None = None,
) -> CaseResult:
    """Draw, simulate, run end to end and score one campaign of the matrix.

    Parameters
    ----------
    seed
        The draw (:func:`draw_campaign`).
    base
        The corridor the set-up is drawn on (preset name or spec).
    workdir
        A folder for ``campaign/`` and ``project/`` (created).
    timeout_s
        Limit for the whole run.
    settings
        Project settings to set after ``init`` (``{section: {key: value}}``), as a user would edit
        ``railsight.yaml``; None keeps what ``init --campaign`` wrote.

    Returns
    -------
    CaseResult
        The figures, with ``failures`` naming every figure that misses the issue's limit.
    """
    from railsight.sim.campaign import simulate_campaign

    started = time.time()
    spec = draw_campaign(seed, base=base)
    workdir.mkdir(parents=True, exist_ok=True)
    campaign, project = workdir / "campaign", workdir / "project"
    if not (campaign / "campaign.json").is_file():
        simulate_campaign(campaign, spec, overwrite=True)
    res = CaseResult(seed, describe(spec), case_needs(spec), is_constant_speed(spec) and spec.creation_time == "absent", 0)
    init = _railsight("init", str(project), "--campaign", str(campaign), "--overwrite", timeout=120)
    if not init.returncode and settings:
        _override_settings(project, settings)
    run = init if init.returncode else _railsight("run", str(project), timeout=timeout_s)
    res.returncode = run.returncode
    if run.returncode:
        lines = [ln for ln in (run.stderr or run.stdout).strip().splitlines() if ln.strip()]
        res.error = lines[-1].strip() if lines else f"exit {run.returncode}"
    for key, value in score_project(project, campaign).items():
        setattr(res, key, value)
    res.abs_gauge_bias_mm = None if res.gauge_bias_mm is None else abs(res.gauge_bias_mm)
    res.abs_clock_error_s = None if res.clock_error_s is None else abs(res.clock_error_s)
    res.seconds = time.time() - started
    figures = FIGURES + (CLOCK_FIGURES if res.clock_case else ())
    if res.returncode:
        res.failures.append(f"run exited {res.returncode}: {res.error}")
    for key, limit, larger_worse in figures:
        value = getattr(res, key)
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            res.failures.append(f"{key} not computed")
        elif (value > limit) if larger_worse else (value < limit):
            res.failures.append(f"{key} {value:g} {'>' if larger_worse else '<'} {limit:g}")
    return res


def worst_rows(results: list[CaseResult]) -> list[str]:
    """Per figure, the worst campaign and its value."""
    lines = []
    for key, limit, larger_worse in FIGURES + CLOCK_FIGURES:
        have = [r for r in results if getattr(r, key) is not None and (r.clock_case or (key, limit, larger_worse) in FIGURES)]
        if not have:
            lines.append(f"worst {key:<18} (not computed on any campaign)")
            continue
        worst = (max if larger_worse else min)(have, key=lambda r: getattr(r, key))
        missing = len(results) - len(have) if (key, limit, larger_worse) in FIGURES else 0
        lines.append(
            f"worst {key:<18} {getattr(worst, key):10.4g} (limit {limit:g}) seed {worst.seed}: {worst.set_up}"
            + (f"  [{missing} campaign(s) without a value]" if missing else "")
        )
    return lines


def to_json(result: CaseResult) -> str:
    """The result as one JSON line."""
    return json.dumps(asdict(result))


def from_json(text: str) -> CaseResult:
    """A result back from :func:`to_json`."""
    return CaseResult(**json.loads(text))
