"""The ``report`` stage: one self-contained HTML page of the whole run.

Reads whatever the project holds (``manifest.json`` for the stage timings and
warnings, ``railsight.yaml``, ``ingest/frames.csv``, ``keyframes/keyframes.csv``,
``reconstruction/summary.json``, ``ortho/ortho.tif``, ``detect/rails.gpkg``,
``evaluate/metrics.json`` and its plots, the GCP file); a section whose
stage has not run says "not run", and why when that stage does not apply to
the project (``Stage.applies``).  The stage table follows the pipeline's
order.  Writes ``report/index.html``: the CSS is
inline and every image a ``data:`` URI, so the page opens with no network
and can be mailed as one file.  A small inline script marks ``<body
data-images="ok">`` once every image has decoded (for headless checks).

Sections: inputs and settings, stages (timings, warnings), trajectory,
key-frame spacing, reconstruction, ortho overview with the detected rails,
gauge along chainage with the tolerance bands, defects, accuracy.
"""

from __future__ import annotations

import base64
import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight import __version__
from railsight.config import Settings, settings_to_yaml
from railsight.errors import InputError, RailsightError
from railsight.io.atomic import atomic_dir
from railsight.io.products.frames import FRAMES_CSV, read_frames
from railsight.io.products.keyframes import KEYFRAMES_CSV, read_keyframes
from railsight.pipeline import Progress, Stage, StageResult, registered_stages
from railsight.project import Project

__all__ = ["STAGE", "REPORT_FILE", "build_report", "run"]

REPORT_FILE = "index.html"
READS = (
    FRAMES_CSV,
    KEYFRAMES_CSV,
    "reconstruction/summary.json",
    "ortho/ortho.tif",
    "detect/rails.gpkg",
    "evaluate/metrics.json",
)


@dataclass
class _Section:
    id: str
    title: str
    blocks: list[dict[str, Any]] = field(default_factory=list)
    not_run: str | None = None

    def text(self, text: str) -> None:
        self.blocks.append({"kind": "text", "text": text})

    def image(self, png: bytes, alt: str) -> None:
        self.blocks.append({"kind": "image", "uri": "data:image/png;base64," + base64.b64encode(png).decode("ascii"), "alt": alt})

    def table(self, header: list[str], rows: list[list[Any]], caption: str | None = None) -> None:
        def cell(v: Any) -> dict[str, Any]:
            if isinstance(v, dict):
                return v
            return {"text": _fmt(v), "cls": "num" if isinstance(v, (int, float)) and not isinstance(v, bool) else ""}

        self.blocks.append({"kind": "table", "header": header, "rows": [[cell(v) for v in r] for r in rows], "caption": caption})


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        return f"{v:.4g}" if abs(v) < 1000 else f"{v:.1f}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def _read_csv(path: Path) -> list[dict[str, str]]:
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            return list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read ({exc.__class__.__name__})", hint="rerun the stage that wrote it") from None


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc.__class__.__name__})", hint="rerun the stage that wrote it") from None


# --------------------------------------------------------------------------- sections


def _inputs_section(project: Project, settings: Settings) -> _Section:
    sec = _Section("inputs", "Inputs and settings")
    inp = settings.inputs
    rows: list[list[Any]] = [
        ["campaign", inp.campaign],
        ["video", inp.video or None],
        ["GNSS", inp.gnss or None],
        ["camera", inp.camera or (f"{len(inp.calibration_images)} chessboard photos" if inp.calibration_images else None)],
        ["GCPs", inp.gcps],
        ["survey", inp.survey],
        ["CRS", settings.project.crs],
        ["line speed (km/h)", settings.project.line_speed_kph],
        [
            "lever arm (m): forward, right, up",
            [inp.lever_arm_m.forward, inp.lever_arm_m.right, inp.lever_arm_m.up] if inp.lever_arm_m is not None else "not set",
        ],
    ]
    sec.table(["input", "value"], rows)
    sec.blocks.append({"kind": "pre", "summary": "all settings (railsight.yaml)", "text": settings_to_yaml(settings)})
    return sec


def _stages_section(project: Project, settings: Settings, width: int) -> tuple[_Section, list[str]]:
    from railsight.report.plots import stage_times_plot

    sec = _Section("stages", "Stages: timings and warnings")
    manifest = project.manifest()
    # Pipeline order (stages not in the manifest left out), then any other record the manifest holds.
    order = [stage.name for stage in registered_stages()]
    names = [n for n in order if n in manifest.stages] + sorted(set(manifest.stages) - set(order))
    names = [n for n in names if n != "report"]
    if not names:
        sec.not_run = "no stage has run yet"
        return sec, []
    rows = []
    all_warnings: list[str] = []
    for n in names:
        rec = manifest.stages[n]
        started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(rec.started)) if rec.started else None
        rows.append([n, {"text": rec.status, "cls": f"status-{rec.status}"}, round(rec.seconds, 2), started, len(rec.warnings), rec.error])
        all_warnings += [f"{n}: {w}" for w in rec.warnings]
    sec.table(["stage", "status", "seconds", "started", "warnings", "error"], rows)
    done = [n for n in names if manifest.stages[n].status == "done"]
    total = sum(manifest.stages[n].seconds for n in done)
    duration = _video_duration(project)
    kpis = [("pipeline time", f"{total:.1f} s")]
    if duration:
        kpis += [("video duration", f"{duration:.1f} s"), ("time / video time", f"{total / duration:.2f}")]
    sec.blocks.append({"kind": "kpis", "items": kpis})
    if done:
        sec.image(stage_times_plot(done, [manifest.stages[n].seconds for n in done], min(width, 1000)), "time per stage")
    cap = settings.report.max_warnings
    for n in names:
        ws = manifest.stages[n].warnings
        if ws:
            items = list(ws[:cap]) + ([f"... and {len(ws) - cap} more"] if len(ws) > cap else [])
            sec.text(f"Warnings of {n}:")
            sec.blocks.append({"kind": "list", "items": items, "cls": "warn"})
    return sec, all_warnings


def _video_duration(project: Project) -> float | None:
    """Seconds of video the pipeline processed (ingest's frame times, else the key frames')."""
    for rel, read in ((FRAMES_CSV, read_frames), (KEYFRAMES_CSV, read_keyframes)):
        p = project.root / rel
        if p.is_file():
            t = read(p).video_time_s
            t = t[np.isfinite(t)]
            if len(t) > 1:
                return float(t.max() - t.min())
    return None


def _trajectory_section(project: Project, settings: Settings, width: int) -> _Section:
    from railsight.io.survey import read_survey_csv
    from railsight.report.plots import trajectory_plot

    sec = _Section("trajectory", "Trajectory")
    frames = project.root / FRAMES_CSV
    if not frames.is_file():
        sec.not_run = "ingest (no frames.csv)"
        return sec
    table = read_frames(frames)
    enh = np.column_stack([table.e, table.n, table.speed_mps])
    ok = np.isfinite(enh[:, 0]) & np.isfinite(enh[:, 1])
    if ok.sum() < 2:
        sec.not_run = "ingest ran without GNSS: frames.csv has no positions"
        return sec
    kf_file = project.root / KEYFRAMES_CSV
    kf = None
    if kf_file.is_file():
        keys = read_keyframes(kf_file)
        kf = np.column_stack([keys.e, keys.n])
    control: dict[str, NDArray[np.float64]] = {}
    if settings.inputs.gcps and project.resolve(settings.inputs.gcps).is_file():
        g = read_survey_csv(project.resolve(settings.inputs.gcps))
        for kind in ("gcp", "check"):
            sel = g.of_kind(kind)
            control[kind] = np.column_stack([sel.e, sel.n])
    path = enh[ok]
    step = np.hypot(*np.diff(path[:, :2], axis=0).T)
    sec.blocks.append({"kind": "kpis", "items": [
        ("frames", str(len(table))),
        ("length", f"{step.sum():.1f} m"),
        ("median speed", f"{np.nanmedian(path[:, 2]) * 3.6:.1f} km/h" if np.isfinite(path[:, 2]).any() else "–"),
        ("frames without GNSS", str(int((~table.gnss_ok).sum()))),
    ]})
    sec.image(trajectory_plot(path[:, :2], path[:, 2], kf, control, width), "camera path in plan")
    return sec


def _keyframes_section(project: Project, width: int) -> _Section:
    from railsight.report.plots import keyframe_spacing_plot

    sec = _Section("keyframes", "Key-frame spacing")
    p = project.root / KEYFRAMES_CSV
    if not p.is_file():
        sec.not_run = "keyframes"
        return sec
    keys = read_keyframes(p)
    v = np.column_stack([keys.frame.astype(np.float64), keys.e, keys.n, keys.overlap])
    if len(v) < 2:
        sec.text(f"{len(v)} key frame(s).")
        return sec
    if np.isfinite(v[:, 1:3]).all():
        spacing, unit = np.hypot(*np.diff(v[:, 1:3], axis=0).T), "m"
    else:
        spacing, unit = np.diff(v[:, 0]), "frames"
    info = _read_json(project.root / "keyframes/keyframes.json") if (project.root / "keyframes/keyframes.json").is_file() else {}
    sec.blocks.append({"kind": "kpis", "items": [
        ("key frames", str(len(keys))),
        ("of frames", str(info.get("frames", "–"))),
        ("target overlap", _fmt(info.get("target_overlap"))),
        ("median overlap", _fmt(info.get("overlap_median"))),
        (f"median spacing ({unit})", f"{np.median(spacing):.2f}"),
    ]})
    sec.image(keyframe_spacing_plot(spacing, v[1:, 3], unit, width), "key-frame spacing and overlap")
    return sec


def _reconstruction_section(project: Project) -> _Section:
    sec = _Section("reconstruction", "Reconstruction")
    p = project.root / "reconstruction/summary.json"
    if not p.is_file():
        sec.not_run = "reconstruct"
        return sec
    s = _read_json(p)
    keys = [
        ("registered", "registered key frames"), ("total", "key frames"), ("models", "models (sizes)"), ("points", "tie points"),
        ("reprojection_px", "mean reprojection error (px)"), ("gcps_used", "GCPs used"), ("gcp_rmse_m", "GCP RMSE (m)"),
        ("checkpoints", "check points"), ("checkpoint_rmse_m", "check point RMSE (m)"), ("gnss_rmse_m", "camera-to-GNSS RMSE (m)"),
        ("georeferenced_by", "georeferenced by"), ("seconds", "seconds"),
    ]
    sec.table(["", "value"], [[label, s.get(k)] for k, label in keys if k in s])
    if "clock_offset_s" in s:
        # Where the clock came from and what the GCPs made of it; the lever arm when estimated.
        rows = [
            ["clock offset (s)", f"{s['clock_offset_s']:.4f}", _fmt_sigma(s.get("clock_sigma_s"), 1000, "ms"), s.get("clock_source")],
            ["prior (ingest)", f"{s['clock_prior_s']:.4f}", _fmt_sigma(s.get("clock_prior_sigma_s"), 1000, "ms"), s.get("clock_prior_source")],
        ]
        arm = s.get("lever_arm_estimate_m")
        if arm:
            rows.append(["lever arm right (m)", f"{arm['right']:+.3f}", _fmt_sigma(arm.get("right_sigma"), 1, "m"), "GCPs"])
            rows.append(["lever arm up (m)", f"{arm['up']:+.3f}", _fmt_sigma(arm.get("up_sigma"), 1, "m"), "GCPs"])
            if arm.get("forward") is not None:
                rows.append(["lever arm forward (m)", f"{arm['forward']:+.3f}", _fmt_sigma(arm.get("forward_sigma"), 1, "m"), "GCPs"])
        if s.get("gnss_sigma_m") is not None:
            rows.append(["GNSS sigma (m)", f"{s['gnss_sigma_m']:.3f}", "", "fitted to the GCPs"])
        sec.table(["", "value", "sigma", "source"], rows, caption=f"clock and lever arm (lever arm: {s.get('lever_arm_source', '–')})")
    for r in s.get("gcps_rejected") or []:
        sec.text(f"GCP {r['id']} left out: the other GCPs place it {r['leave_one_out_m']:.3f} m from its survey.")
    cp = project.root / "reconstruction/checkpoints.csv"
    if cp.is_file():
        checks = _read_csv(cp)
        if checks:
            sec.table(["check point", "dE (m)", "dN (m)", "dh (m)"], [[r["id"], *(_num(r.get(c)) for c in ("dE", "dN", "dh"))] for r in checks],
                      caption="check points: model minus survey")
    return sec


def _fmt_sigma(v: float | None, factor: float, unit: str) -> str:
    return "–" if v is None else f"± {v * factor:.3g} {unit}"


def _num(v: str | None) -> float | None:
    try:
        return float(v) if v not in (None, "") else None
    except ValueError:
        return None


@dataclass
class _DetectData:
    rails: list[tuple[NDArray[np.float64], str, int]]
    gauge: dict[int, tuple[NDArray[np.float64], NDArray[np.float64], list[str], NDArray[np.float64]]]
    defects: list[tuple[NDArray[np.float64], dict[str, Any]]]


def _read_detect(project: Project, settings: Settings) -> _DetectData | None:
    from railsight.io.layers import layer_names, read_layer

    p = project.root / "detect/rails.gpkg"
    if not p.is_file():
        return None
    names = layer_names(p)
    crs = settings.project.crs
    rails: list[tuple[NDArray[np.float64], str, int]] = []
    if "rails" in names:
        lay = read_layer(p, "rails", crs)
        # read_layer's columns are arrays (Layer's Mapping[str, ArrayLike] is the writer's looser contract).
        sides = np.asarray(lay.attributes.get("side", np.full(len(lay.geometries), "")))
        tracks = np.asarray(lay.attributes.get("track_id", np.zeros(len(lay.geometries), int)))
        rails = [(np.asarray(g.coords)[:, :2], str(s), int(t)) for g, s, t in zip(lay.geometries, sides, tracks, strict=True)]
    gauge: dict[int, tuple[NDArray[np.float64], NDArray[np.float64], list[str], NDArray[np.float64]]] = {}
    if "gauge" in names:
        lay = read_layer(p, "gauge", crs)
        n = len(lay.geometries)
        tr = np.asarray(lay.attributes.get("track_id", np.zeros(n, int)), dtype=np.int64)
        ch = np.asarray(lay.attributes.get("chainage_m", np.arange(n, dtype=float)), dtype=np.float64)
        g = np.asarray(lay.attributes.get("gauge_mm", np.full(n, np.nan)), dtype=np.float64)
        dev = np.asarray(lay.attributes.get("deviation_mm", np.full(n, np.nan)), dtype=np.float64)
        st = [str(s) for s in np.asarray(lay.attributes.get("status", np.full(n, "ok")))]
        for t in sorted(set(tr.tolist())):
            m = tr == t
            gauge[t] = (ch[m], g[m], [s for s, k in zip(st, m, strict=True) if k], dev[m])
    defects: list[tuple[NDArray[np.float64], dict[str, Any]]] = []
    if "defects" in names:
        lay = read_layer(p, "defects", crs)
        columns = {k: np.asarray(v) for k, v in lay.attributes.items()}
        for i, geom in enumerate(lay.geometries):
            attrs = {k: (v[i].item() if hasattr(v[i], "item") else v[i]) for k, v in columns.items()}
            defects.append((np.asarray(geom.coords)[:, :2], attrs))
    return _DetectData(rails, gauge, defects)


def _read_ortho(project: Project, width: int) -> tuple[NDArray[np.uint8], tuple[float, float, float, float]] | None:
    """The orthophoto decimated to about ``width`` pixels (its overviews make this cheap), RGBA."""
    import rasterio
    from rasterio.enums import Resampling

    p = project.root / "ortho/ortho.tif"
    if not p.is_file():
        return None
    try:
        with rasterio.open(p) as ds:
            scale = max(1.0, max(ds.width, ds.height) / width)
            shape = (max(1, int(ds.height / scale)), max(1, int(ds.width / scale)))
            bands = min(ds.count, 4)
            data = ds.read(list(range(1, bands + 1)), out_shape=(bands, *shape), resampling=Resampling.average)
            b = ds.bounds
    except rasterio.errors.RasterioIOError as exc:
        raise InputError(f"{p}: cannot read the orthophoto ({exc})", hint="rerun 'railsight ortho'") from None
    img = np.moveaxis(data, 0, -1)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if bands == 1:
        img = np.repeat(img, 3, axis=2)
    if img.shape[2] == 3:
        img = np.concatenate([img, np.full(img.shape[:2] + (1,), 255, np.uint8)], axis=2)
    return img, (b.left, b.right, b.bottom, b.top)


def _ortho_section(project: Project, det: _DetectData | None, width: int) -> _Section:
    from railsight.report.plots import ortho_overview

    sec = _Section("ortho", "Orthophoto and detected rails")
    ortho = _read_ortho(project, width)
    if ortho is None and det is None:
        sec.not_run = "ortho and detect"
        return sec
    if ortho is None:
        sec.text("not run: ortho (the detected rails are drawn alone)")
    if det is None:
        sec.text("not run: detect (the orthophoto is shown without rails)")
    rails = [(c, s) for c, s, _ in det.rails] if det else []
    defects = [c for c, _ in det.defects] if det else []
    img, extent = (ortho if ortho is not None else (None, None))
    if det is not None:
        lengths = [float(np.hypot(*np.diff(c, axis=0).T).sum()) for c, _, _ in det.rails]
        sec.blocks.append({"kind": "kpis", "items": [
            ("rails", str(len(det.rails))), ("tracks", str(len({t for _, _, t in det.rails}))),
            ("rail length", f"{sum(lengths):.1f} m"), ("defects", str(len(det.defects))),
        ]})
    sec.image(ortho_overview(img, extent, rails, defects, width), "orthophoto with the detected rails")
    return sec


def _bands(settings: Settings, det: _DetectData) -> list[tuple[float, float, str, str | None]]:
    """Tolerance bands as deviations: from report.gauge_bands_mm, else where detect's classes change."""
    if settings.report.gauge_bands_mm:
        il, al, ah, ih = settings.report.gauge_bands_mm
        return [(al, ah, "tab:green", "ok"), (il, al, "tab:orange", "alert"), (ah, ih, "tab:orange", None),
                (il - 100, il, "tab:red", "intervention"), (ih, ih + 100, "tab:red", None)]
    dev = np.concatenate([d for _, _, _, d in det.gauge.values()]) if det.gauge else np.zeros(0)
    st = np.array(sum((s for _, _, s, _ in det.gauge.values()), []))
    if not len(dev) or not np.isfinite(dev).any():
        return []

    def edge(kinds: tuple[str, ...], sign: float) -> float | None:
        m = np.isin(st, kinds) & (np.sign(dev) == sign)
        return float(sign * np.min(np.abs(dev[m]))) if m.any() else None

    bands: list[tuple[float, float, str, str | None]] = []
    for sign in (1.0, -1.0):
        a, i = edge(("alert", "intervention"), sign), edge(("intervention",), sign)
        if a is not None:
            far = i if i is not None else sign * max(abs(a) + 5, float(np.nanmax(np.abs(dev))) + 2)
            bands.append((min(a, far), max(a, far), "tab:orange", "alert (as classed)"))
        if i is not None:
            bands.append((min(i, sign * 200), max(i, sign * 200), "tab:red", "intervention (as classed)"))
    return bands


def _gauge_section(settings: Settings, det: _DetectData | None, width: int) -> _Section:
    from railsight.report.plots import gauge_plot

    sec = _Section("gauge", "Gauge along the line")
    if det is None:
        sec.not_run = "detect"
        return sec
    if not det.gauge:
        sec.text("detect found no track, so there is no gauge to show.")
        return sec
    nominal = settings.evaluate.nominal_gauge_mm
    bands = _bands(settings, det)
    if not settings.report.gauge_bands_mm:
        sec.text("Bands: where detect's classification of the points changes (set report.gauge_bands_mm to draw fixed limits).")
    sec.image(gauge_plot({t: (c, g, s) for t, (c, g, s, _) in det.gauge.items()}, nominal, bands, width), "gauge along chainage")
    rows = []
    for t, (_c, g, s, _d) in sorted(det.gauge.items()):
        counts = {k: s.count(k) for k in ("ok", "alert", "intervention")}
        rows.append([t, len(g), float(np.nanmean(g)), float(np.nanmin(g)), float(np.nanmax(g)), counts["ok"], counts["alert"], counts["intervention"]])
    sec.table(["track", "points", "mean (mm)", "min (mm)", "max (mm)", "ok", "alert", "intervention"], rows)
    return sec


def _defects_section(det: _DetectData | None) -> _Section:
    sec = _Section("defects", "Defects")
    if det is None:
        sec.not_run = "detect"
        return sec
    if not det.defects:
        sec.text("No stretch out of tolerance.")
        return sec
    first = ("track_id", "from_chainage_m", "to_chainage_m", "max_deviation_mm", "status")
    found = {k for _, a in det.defects for k in a}
    keys = [k for k in first if k in found] + sorted(found - set(first))
    rows = []
    for coords, attrs in det.defects:
        row: list[Any] = []
        for k in keys:
            v = attrs.get(k)
            row.append({"text": _fmt(v), "cls": f"st-{v}"} if k == "status" else v)
        rows.append(row + [float(np.hypot(*np.diff(coords, axis=0).T).sum())])
    sec.table([*keys, "length (m)"], rows)
    return sec


def _accuracy_section(project: Project) -> _Section:
    sec = _Section("accuracy", "Accuracy")
    p = project.root / "evaluate/metrics.json"
    if not p.is_file():
        sec.not_run = "evaluate"
        return sec
    m = _read_json(p)
    ref = m.get("reference") or {}
    head = [("checkpoint_rmse_m", "check point RMSE (m)"), ("rail_rmse_m", "rail RMSE (m)"), ("gauge_rmse_mm", "gauge RMSE (mm)"),
            ("completeness", "completeness"), ("correctness", "correctness"), ("false_detection_m", "false detections (m)")]
    sec.table(["figure", "value", "against"], [[label, m.get(k), ref.get(k)] for k, label in head])
    for name in ("survey", "truth"):
        block = m.get(name) or {}
        cp = block.get("checkpoints")
        if cp:
            sec.table(["n", "dE", "dN", "dh", "planimetric", "3-D", "max 3-D"],
                      [[cp["n"], cp["rmse_e_m"], cp["rmse_n_m"], cp["rmse_h_m"], cp["rmse_planimetric_m"], cp["rmse_3d_m"], cp["max_3d_m"]]],
                      caption=f"check point RMSE against the {name} (m)")
        rails = block.get("rails")
        if rails:
            rows = [[k, v] for k, v in rails.items() if not isinstance(v, dict)]
            gauge = rails.get("gauge") or block.get("gauge")
            if gauge:
                rows += [[f"gauge {k}", v] for k, v in gauge.items()]
            sec.table(["", "value"], rows, caption=f"rails against the {name}")
        elif block.get("gauge"):
            sec.table(["", "value"], [[f"gauge {k}", v] for k, v in block["gauge"].items()], caption=f"gauge against the {name}")
    for why in (m.get("not_computed") or {}).values():
        sec.text(f"not computed: {why}")
    for png in m.get("plots") or []:
        f = project.root / "evaluate" / png
        if f.is_file():
            sec.image(f.read_bytes(), png)
    return sec


# --------------------------------------------------------------------------- page

#: The stage whose output each section shows (a section without it says whether that stage applies).
SECTION_STAGES = {
    "trajectory": "ingest",
    "keyframes": "keyframes",
    "reconstruction": "reconstruct",
    "ortho": "ortho",
    "gauge": "detect",
    "defects": "detect",
    "accuracy": "evaluate",
}


def _say_what_does_not_apply(sections: list[_Section], project: Project, settings: Settings) -> None:
    """Make each "not run" section whose stage does not apply to this project say so, and why."""
    stages = {stage.name: stage for stage in registered_stages()}
    reasons: dict[str, str | None] = {}
    for sec in sections:
        name = SECTION_STAGES.get(sec.id)
        if sec.not_run is None or name not in stages:
            continue
        if name not in reasons:
            try:
                reasons[name] = stages[name].applies(project, settings)
            except RailsightError:
                reasons[name] = None  # the stage would report what is wrong itself when run
        if reasons[name]:
            sec.not_run = f"{name} does not apply ({reasons[name]})"



def build_report(project: Project, settings: Settings, progress: Progress | None = None) -> tuple[str, list[str]]:
    """The report page's HTML and the names of the sections marked "not run"."""
    import jinja2

    from railsight.pipeline import NullProgress

    progress = progress or NullProgress()
    width = settings.report.image_width_px
    progress.start(9, "sections")
    sections: list[_Section] = []
    sections.append(_inputs_section(project, settings))
    progress.advance()
    stages, _ = _stages_section(project, settings, width)
    sections.append(stages)
    progress.advance()
    for make in (lambda: _trajectory_section(project, settings, width), lambda: _keyframes_section(project, width),
                 lambda: _reconstruction_section(project)):
        sections.append(make())
        progress.advance()
    det = _read_detect(project, settings)
    sections.append(_ortho_section(project, det, width))
    progress.advance()
    sections.append(_gauge_section(settings, det, width))
    sections.append(_defects_section(det))
    progress.advance()
    sections.append(_accuracy_section(project))
    _say_what_does_not_apply(sections, project, settings)
    progress.advance()
    env = jinja2.Environment(
        loader=jinja2.PackageLoader("railsight.report", "templates"),
        autoescape=True,  # every value shown comes from files: escape it
        trim_blocks=True,
        lstrip_blocks=True,
    )
    html = env.get_template("index.html.j2").render(
        title=settings.report.title,
        project=str(project.root),
        generated=time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        version=__version__,
        sections=sections,
    )
    progress.advance()
    return html, [s.id for s in sections if s.not_run]


def run(project: Project, settings: Settings, progress: Progress) -> StageResult:
    """Write ``report/index.html``; see the module docstring."""
    html, not_run = build_report(project, settings, progress)
    out_dir = project.stage_dir("report")
    with atomic_dir(out_dir) as tmp:
        (tmp / REPORT_FILE).write_text(html, encoding="utf-8")
    return StageResult(
        outputs=[out_dir],
        warnings=[f"sections not run: {', '.join(not_run)}"] if not_run else [],
        summary={"report": str(out_dir / REPORT_FILE), "bytes": len(html.encode()), "not_run": not_run},
    )


def _inputs(project: Project, settings: Settings) -> list[Path]:
    # Listed here rather than through ``after``: the report shows whatever
    # exists, and a stage with ``after`` is refused while those have not run.
    paths = [project.root / rel for rel in READS]
    if settings.inputs.gcps:
        paths.append(project.resolve(settings.inputs.gcps))
    return paths


STAGE = Stage(name="report", folder="report", section="report", after=(), inputs=_inputs, run=run)
