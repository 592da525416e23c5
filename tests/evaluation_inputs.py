"""Inputs for the evaluate and report tests, written exactly as the stage contracts say.

A simulated campaign *without its video* (survey, GCPs, campaign.json and the
exact truth take well under a second; rendering is what costs), a project
pointing at it, and the later stages' outputs made from the truth with a
known error: ``reconstruction/checkpoints.csv`` and ``detect/rails.gpkg``
(layers ``rails``, ``centerlines``, ``gauge``, ``defects``).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString

from railsight.config import settings_from_mapping
from railsight.io.geojson import read_lines_geojson
from railsight.io.gpkg import Layer, line_layer, point_layer, write_gpkg
from railsight.io.table import csv_text
from railsight.project import Project, create_project


def write_truth_campaign(root: Path, preset: str = "test-curve", **overrides: object) -> Path:
    """Write a campaign's survey, GCPs, campaign.json and truth/ (no video, no chessboards)."""
    from railsight.core.lens import PAPER_HERO5
    from railsight.sim import campaign as sc
    from railsight.sim.motion import Motion
    from railsight.sim.presets import campaign_spec
    from railsight.sim.world import World

    spec = campaign_spec(preset, **overrides)
    root.mkdir(parents=True, exist_ok=True)
    world = World(sc.world_spec_for(spec))
    motion = Motion(world.alignment, sc.motion_spec_for(spec))
    utc0, clock_error = sc.video_start_utc(spec)
    sc._write_survey(root, world, spec)
    sc._write_campaign_json(root, world, spec)
    sc._write_truth(root, world, motion, motion.trajectory(), PAPER_HERO5.scaled(spec.image_scale), spec, utc0, clock_error)
    return root


def make_project(root: Path, campaign: Path, crs: str = "EPSG:32636") -> Project:
    """A project whose inputs are the campaign's survey and GCPs (and its truth)."""
    settings = settings_from_mapping(
        {
            "project": {"crs": crs},
            "inputs": {"campaign": str(campaign), "survey": str(campaign / "survey.csv"), "gcps": str(campaign / "gcps.csv")},
        }
    )
    return create_project(root, settings)


def truth_lines(campaign: Path, name: str) -> list[tuple[np.ndarray, dict]]:
    """The truth LineStrings of ``truth/<name>`` with their properties."""
    return read_lines_geojson(campaign / "truth" / name)


def shifted(coords: np.ndarray, offset_m: float) -> np.ndarray:
    """A polyline moved sideways by ``offset_m`` (positive: to its left)."""
    line = shapely.offset_curve(LineString(np.asarray(coords)[:, :2]), offset_m)
    return np.asarray(line.coords)


def write_rails_gpkg(
    project: Project,
    rails: list[np.ndarray],
    track_ids: list[int],
    sides: list[str],
    gauge_xy: np.ndarray | None = None,
    gauge_mm: np.ndarray | None = None,
    status: list[str] | None = None,
    crs: str = "EPSG:32636",
) -> Path:
    """``detect/rails.gpkg`` with the layers of the detect contract."""
    layers: list[Layer] = [
        line_layer(
            "rails", rails,
            {"track_id": np.array(track_ids, dtype=np.int64), "side": np.array(sides),
             "length_m": np.array([LineString(r[:, :2]).length for r in rails])},
        )
    ]
    tracks = sorted(set(track_ids))
    centres = []
    for t in tracks:
        left = [r for r, tt, s in zip(rails, track_ids, sides, strict=True) if tt == t and s == "left"]
        right = [r for r, tt, s in zip(rails, track_ids, sides, strict=True) if tt == t and s == "right"]
        if left and right:
            n = min(len(left[0]), len(right[0]))
            centres.append((left[0][:n, :2] + right[0][:n, :2]) / 2)
    if centres:
        layers.append(line_layer("centerlines", centres, {"track_id": np.array(tracks[: len(centres)], dtype=np.int64)}))
    if gauge_xy is not None and gauge_mm is not None and len(gauge_xy):
        dev = np.asarray(gauge_mm) - 1435.0
        st = status or ["ok" if -9 <= d <= 35 else "intervention" for d in dev]
        layers.append(
            point_layer(
                "gauge", gauge_xy[:, 0], gauge_xy[:, 1],
                attributes={"track_id": np.zeros(len(gauge_xy), np.int64), "chainage_m": np.arange(len(gauge_xy), dtype=float),
                            "gauge_mm": np.asarray(gauge_mm, float), "deviation_mm": dev, "status": np.array(st)},
            )
        )
        bad = [i for i, s in enumerate(st) if s != "ok"]
        if len(bad) >= 2:
            seg = gauge_xy[bad[0] : bad[-1] + 1]
            layers.append(
                line_layer("defects", [seg], {"track_id": np.zeros(1, np.int64), "from_chainage_m": np.array([float(bad[0])]),
                                              "to_chainage_m": np.array([float(bad[-1])]),
                                              "max_deviation_mm": np.array([float(np.max(np.abs(dev[bad])))]),
                                              "status": np.array(["intervention"])})
            )
    target = project.stage_dir("detect") / "rails.gpkg"
    target.parent.mkdir(parents=True, exist_ok=True)
    return write_gpkg(target, layers, crs)


def centreline_gauge_points(campaign: Path, step_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step_m`` on track 0's true centre line and the true gauge there (mm).

    The centre line's vertices start at chainage 0, so length along it is the
    chainage of truth/gauge.csv.
    """
    centre = LineString(truth_lines(campaign, "centerlines.geojson")[0][0][:, :2])
    with (campaign / "truth" / "gauge.csv").open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["track_id"] == "0"]
    ch = np.array([float(r["chainage_m"]) for r in rows])
    g = np.array([float(r["gauge_mm"]) for r in rows])
    s = np.arange(step_m, centre.length - step_m, step_m)
    xy = shapely.get_coordinates(shapely.line_interpolate_point(centre, s))
    return xy, np.interp(s, ch, g)


def write_checkpoints(project: Project, rows: list[tuple[str, float, float, float]]) -> Path:
    """``reconstruction/checkpoints.csv`` (``id, dE, dN, dh``: model minus survey)."""
    target = project.stage_dir("reconstruction") / "checkpoints.csv"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(csv_text(["id", "dE", "dN", "dh"], ([i, f"{a:.4f}", f"{b:.4f}", f"{c:.4f}"] for i, a, b, c in rows)))
    return target


def write_ortho(project: Project, campaign: Path, gsd_m: float = 0.05, crs: str = "EPSG:32636") -> Path:
    """``ortho/ortho.tif`` as the contract says (tiled, RGBA uint8, alpha 0 = no data), with the true rails drawn.

    Ballast grey inside 4 m of the camera path, no data outside, the rail heads dark.
    """
    import cv2
    import rasterio
    from rasterio.transform import from_origin

    with (campaign / "truth" / "poses.csv").open(newline="") as fh:
        path = np.array([[float(r["e"]), float(r["n"])] for r in csv.DictReader(fh)])
    e0, n0 = path.min(axis=0) - 6.0
    e1, n1 = path.max(axis=0) + 6.0
    w, h = int((e1 - e0) / gsd_m), int((n1 - n0) / gsd_m)

    def px(xy: np.ndarray) -> np.ndarray:
        return np.column_stack([(xy[:, 0] - e0) / gsd_m, (n1 - xy[:, 1]) / gsd_m]).round().astype(np.int32)

    rgba = np.zeros((h, w, 4), np.uint8)
    cv2.polylines(rgba, [px(path)], False, (150, 140, 130, 255), thickness=int(8.0 / gsd_m))
    for coords, _ in truth_lines(campaign, "rails.geojson"):
        cv2.polylines(rgba, [px(coords)], False, (60, 55, 50, 255), thickness=max(1, int(0.072 / gsd_m)))
    rgba[rgba[..., 3] == 0, :3] = 0
    target = project.stage_dir("ortho") / "ortho.tif"
    target.parent.mkdir(parents=True, exist_ok=True)
    profile = {"driver": "GTiff", "width": w, "height": h, "count": 4, "dtype": "uint8", "crs": crs,
               "transform": from_origin(e0, n1, gsd_m, gsd_m), "tiled": True, "blockxsize": 256, "blockysize": 256,
               "compress": "deflate", "photometric": "RGB", "alpha": "YES"}
    with rasterio.open(target, "w", **profile) as ds:
        ds.write(np.moveaxis(rgba, -1, 0))
    return target


def write_early_stage_outputs(project: Project, campaign: Path, every: int = 6) -> None:
    """``ingest/frames.csv`` and ``keyframes/keyframes.csv`` (DESIGN.md columns) from the true camera poses."""
    with (campaign / "truth" / "poses.csv").open(newline="") as fh:
        poses = list(csv.DictReader(fh))
    frames = [[r["frame"], r["video_time_s"], r["utc"], r["e"], r["n"], r["h"], "0", r["speed_mps"], "0", "true"] for r in poses]
    d = project.stage_dir("ingest")
    d.mkdir(parents=True, exist_ok=True)
    (d / "frames.csv").write_text(csv_text(["frame", "video_time_s", "utc", "e", "n", "h", "heading_deg", "speed_mps", "clip", "gnss_ok"], frames))
    keys = [[r["frame"], r["video_time_s"], f"images/{int(r['frame']):06d}.jpg", r["e"], r["n"], r["h"], "" if i == 0 else "0.9", "120"]
            for i, r in enumerate(poses[::every])]
    d = project.stage_dir("keyframes")
    d.mkdir(parents=True, exist_ok=True)
    (d / "keyframes.csv").write_text(csv_text(["frame", "video_time_s", "image", "e", "n", "h", "overlap", "inliers"], keys))
