"""The ``reconstruct`` stage: SfM of the key frames (pycolmap, CPU), GNSS pose priors, GCP georeferencing.

Reads ``keyframes/`` (images, masks, keyframes.csv with each key frame's GNSS
camera position, keyframes.json with the pinhole camera of the undistorted
images), ``inputs.gcps`` (survey CSV: ``gcp`` points control the model,
``check`` points only measure it) and ``inputs.gcp_list`` (ODM
``gcp_list.txt``: hand-picked image observations in key-frame pixels).
Writes ``reconstruction/``:

``sparse/0`` (``sparse/1`` ... for further partial models)
    COLMAP binary model (cameras.bin, images.bin, points3D.bin, ...) in
    *local* coordinates: project CRS minus ``georef.json``'s ``origin``.
``sparse.ply``
    The points of all models in absolute project-CRS coordinates (double).
``georef.json``
    ``crs``, ``origin``, the GNSS alignment and the GCP similarity
    (model → local CRS), GCP residuals, GCP observations used.
``summary.json``
    ``registered``, ``total``, ``reprojection_px``, ``gcp_rmse_m``,
    ``checkpoint_rmse_m``, ``seconds`` (DESIGN.md) and more.
``checkpoints.csv``
    ``id, dE, dN, dh`` (model minus survey) per check point seen twice or more,
    and ``inside``: ``yes`` when the train drove past it (``checkpoint_rmse_m``
    is over these), ``no`` for one ahead of the last key frame, seen only from
    a distance (reported apart as ``checkpoint_rmse_beyond_track_m``).
``unregistered.txt``
    Key frames no model registered.

How:

1. SIFT features (pycolmap) on the key frames with their masks; one shared
   PINHOLE camera from keyframes.json (raw frames: SIMPLE_RADIAL), held fixed
   unless ``reconstruct.refine_intrinsics``.
2. Sequential matching (each key frame with the next few: a forward-moving
   camera sees the same ground only in its neighbours) plus spatial matching
   of GNSS-near key frames (pose priors in the database).
3. Incremental mapping with the GNSS positions as pose priors (local
   Cartesian, robust loss); the initial pair may be almost pure forward
   motion, so COLMAP's forward-motion and triangulation-angle limits for the
   initial pair are relaxed.
4. Each model is aligned to its GNSS positions by a robust similarity, so all
   partial models share one frame (that is the merge: they are written side
   by side in the same coordinates, not fused into one track graph).
5. ArUco targets detected in the key frames (and ODM observations) are
   triangulated (DLT + robust refinement); GCPs are the survey's truth: one is
   left out only when the other GCPs place it far from its survey
   (:func:`railsight.core.georef.reject_gcp_outliers`, leave-one-out), never
   the set; a similarity maps the model onto them.  The clock offset of each
   video (and, when ingest's ``lever_arm_source`` is ``unknown``, the lever
   arm's right and up parts) and the GNSS sigma are fitted to the GCP-tied
   cameras (:func:`railsight.core.georef.fit_gnss_offsets`: every GNSS
   position moves along ingest's trajectory by velocity × dt; ingest's offset
   and sigma are the prior); metres of disagreement left are an error.  Then
   a bundle adjustment
   (:func:`railsight.core.gcp_adjust.adjust_bundle`, SciPy: pycolmap 4.2.1
   cannot add observations to images that have points2D) refines the poses
   and the longest-track tie points under tie reprojections, GNSS camera
   centre priors (with the clock and lever-arm corrections as unknowns) and
   the reprojections of the fixed surveyed GCPs, so the
   control corrects the model's bending; the other tie points follow by a
   points-only pycolmap BA.  Check points never enter it.
6. Check points are triangulated in the final model and compared to the survey.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.config import ReconstructSettings, Settings
from railsight.core.georef import Similarity, fit_similarity_robust, triangulate_point, within_track_span
from railsight.core.metrics import rms_3d as _rms
from railsight.core.timesync import GCP_PENDING
from railsight.errors import InputError, ProcessingError, ProjectError
from railsight.io.atomic import atomic_dir
from railsight.io.checkpoints import CHECKPOINT_COLUMNS
from railsight.io.checkpoints import summary_number as _num
from railsight.io.colmap_model import read_keyframes_csv, write_ply
from railsight.io.table import csv_text
from railsight.pipeline import Progress, Stage, StageResult, merge_hook
from railsight.project import Project

log = logging.getLogger(__name__)

__all__ = ["STAGE", "ReconstructInputs", "read_inputs", "run"]

# COLMAP pixel coordinates = OpenCV pixel coordinates + 0.5 (COLMAP's first pixel
# centre is at (0.5, 0.5)).  Measured on the 10 km/h campaign: with the shift the
# GCP reprojections after the adjustment fall from 1.1 to 0.8 px.
COLMAP_PIXEL_OFFSET = 0.5


# --------------------------------------------------------------------------- inputs


@dataclass
class _KeyFrames:
    names: list[str]
    local: NDArray[np.float64]  # (N, 3) GNSS camera positions minus origin; NaN where unknown
    origin: NDArray[np.float64]
    camera: dict[str, Any]
    undistorted: bool
    # The camera centres once the GCPs placed the model: where the train drove even when the
    # GNSS positions are moved along the track by a wrong (provisional) clock.
    tied: NDArray[np.float64] | None = None

    @property
    def track(self) -> NDArray[np.float64]:
        """The GNSS camera positions that are known, in key-frame order (local coordinates); the GCP-tied centres once known."""
        if self.tied is not None and len(self.tied) >= 2:
            return self.tied
        return self.local[np.all(np.isfinite(self.local), axis=1)]

    def drove_past(self, xyz: NDArray[np.float64]) -> bool:
        """Whether a point (local coordinates) lies alongside the key frames' track, not beyond its ends."""
        return bool(within_track_span(np.asarray(xyz)[None], self.track)[0])


def _read_keyframes(project: Project, cfg: ReconstructSettings) -> _KeyFrames:
    kf_dir = project.stage_dir("keyframes")
    meta_path = kf_dir / "keyframes.json"
    if not meta_path.is_file():
        raise ProjectError(f"{meta_path}: missing", hint="run 'railsight keyframes' first")
    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    rows = read_keyframes_csv(kf_dir / "keyframes.csv")
    if len(rows) < cfg.min_keyframes:
        raise ProcessingError(
            f"only {len(rows)} key frame(s) in {kf_dir / 'keyframes.csv'}; a reconstruction needs at least {cfg.min_keyframes}",
            hint="use a longer video or a higher keyframes.overlap",
        )
    names, enh = [], []
    for r in rows:
        names.append(r["image"])
        try:
            enh.append([float(r.get("e") or "nan"), float(r.get("n") or "nan"), float(r.get("h") or "nan")])
        except ValueError:
            enh.append([math.nan] * 3)
    missing = [n for n in names if not (kf_dir / n).is_file()]
    if missing:
        raise ProjectError(f"key frame image {kf_dir / missing[0]} is missing ({len(missing)} in all)", hint="rerun 'railsight keyframes --force'")
    xyz = np.asarray(enh, dtype=np.float64)
    ok = np.all(np.isfinite(xyz), axis=1)
    if ok.sum() < 3:
        raise ProcessingError(
            "fewer than 3 key frames have a GNSS position; the model cannot be georeferenced",
            hint="run 'railsight ingest' with the GNSS log before 'railsight keyframes'",
        )
    # A whole-metre origin keeps local coordinates small (float64 precision, solver scaling) and readable.
    origin = np.round(np.median(xyz[ok], axis=0))
    return _KeyFrames(names, xyz - origin, origin, dict(meta["camera"]), bool(meta.get("undistorted", True)))


@dataclass
class _Timing:
    """How the key frames' GNSS positions depend on the clock offset and the lever arm (from ingest's outputs).

    ``video`` and ``times`` per key frame; per video the trajectory of
    frames.csv (local coordinates, ingest's offset applied) and ingest's offset
    as the prior; the body right vector of each key frame for the lever arm.
    """

    video: NDArray[np.int64]
    times: NDArray[np.float64]
    trajectories: list[Any]  # core.georef.Trajectory per video
    right: NDArray[np.float64]
    forward: NDArray[np.float64]
    prior_s: list[float]
    prior_sigma_s: list[float]
    prior_source: list[str]
    lever_arm_m: dict[str, float]
    lever_source: str

    @property
    def estimate_lever(self) -> bool:
        return self.lever_source == "unknown"

    @property
    def clock_pending(self) -> bool:
        """Ingest found no clock source: its offset is provisional until fitted to the GCPs."""
        return GCP_PENDING in self.prior_source


def _read_timing(project: Project, kfs: _KeyFrames) -> _Timing | None:
    """The key frames' clock model from ingest's frames.csv and ingest.json, or None when ingest's outputs lack it."""
    import csv

    from railsight.core.georef import Trajectory, forward_vectors, right_vectors

    ing = project.stage_dir("ingest")
    try:
        meta = json.loads((ing / "ingest.json").read_text(encoding="utf-8"))
        with (ing / "frames.csv").open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
        kf_rows = read_keyframes_csv(project.stage_dir("keyframes") / "keyframes.csv")
    except (OSError, ValueError):
        return None
    videos = meta.get("videos") or []
    if not videos or not rows:
        return None
    starts = [int(v.get("first_frame", 0)) for v in videos]

    def video_of(row: dict[str, str]) -> int:
        if row.get("video") not in (None, ""):
            return int(row["video"])
        return int(np.searchsorted(starts, int(row["frame"]), side="right") - 1)

    try:
        frame = np.asarray([int(r["frame"]) for r in rows])
        vid = np.asarray([video_of(r) for r in rows])
        t = np.asarray([float(r["video_time_s"]) for r in rows])
        xyz = np.asarray([[float(r[k] or "nan") for k in ("e", "n", "h")] for r in rows]) - kfs.origin
        heading = np.asarray([float(r.get("heading_deg") or "nan") for r in rows])
        ok = np.asarray([r.get("gnss_ok", "true") != "false" for r in rows]) & np.all(np.isfinite(xyz), axis=1)
        by_frame = {int(f): i for i, f in enumerate(frame)}
        kf_index = [by_frame[int(r["frame"])] for r in kf_rows]
    except (KeyError, ValueError):
        return None
    if [r["image"] for r in kf_rows] != kfs.names:
        return None
    trajectories = []
    for v in range(len(videos)):
        m = (vid == v) & ok
        if m.sum() < 2:
            return None
        order = np.argsort(t[m], kind="stable")
        trajectories.append(Trajectory(t[m][order], xyz[m][order]))
    right = right_vectors(np.nan_to_num(heading[kf_index]))
    forward = forward_vectors(np.nan_to_num(heading[kf_index]))
    arm = meta.get("lever_arm_m") or {}
    return _Timing(
        video=vid[kf_index], times=t[kf_index], trajectories=trajectories, right=right, forward=forward,
        prior_s=[float(v["clock_offset_s"]) for v in videos],
        prior_sigma_s=[float(v.get("clock_sigma_s") or 0.0) for v in videos],
        prior_source=[str(v.get("clock_source") or v.get("clock_method") or "unknown") for v in videos],
        lever_arm_m={k: float(arm.get(k, 0.0)) for k in ("forward", "right", "up")},
        # Today's ingest (no lever_arm_source) applies the arm of the settings.
        lever_source=str(meta.get("lever_arm_source") or "settings"),
    )


# --------------------------------------------------------------------------- pycolmap steps


def _mask_dir(kf_dir: Path, names: list[str], work: Path) -> Path:
    """COLMAP wants ``<mask_path>/<image name>.png``; the key-frame masks are ``masks/<basename>.png``."""
    out = work / "masks"
    for name in names:
        src = kf_dir / "masks" / (Path(name).name + ".png")
        if not src.is_file():
            continue
        dst = out / (name + ".png")
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.symlink(src.resolve(), dst)
        except OSError:
            shutil.copyfile(src, dst)
    return out


def _features_and_matches(db_path: Path, kf_dir: Path, kfs: _KeyFrames, cfg: ReconstructSettings, work: Path) -> None:
    import pycolmap

    cam = kfs.camera
    reader = pycolmap.ImageReaderOptions()
    if kfs.undistorted:
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{cam['fx']},{cam['fy']},{cam['cx']},{cam['cy']}"
    else:
        reader.camera_model = "SIMPLE_RADIAL"
        reader.camera_params = f"{cam['fx']},{cam['cx']},{cam['cy']},0"
    reader.mask_path = str(_mask_dir(kf_dir, kfs.names, work))
    ext = pycolmap.FeatureExtractionOptions()
    ext.max_image_size = cfg.max_image_size
    ext.num_threads = cfg.num_threads
    ext.sift.max_num_features = cfg.max_features
    # COLMAP's default (-1) upsamples each image before SIFT; measured on a 960x540
    # key frame: 3.6 s vs 0.43 s, and the camera's own resolution is enough here.
    ext.sift.first_octave = cfg.sift_first_octave
    pycolmap.extract_features(
        db_path, kf_dir, image_names=kfs.names, camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu,
    )
    # Pose priors: GNSS camera centres in local Cartesian coordinates (never raw UTM).
    cov = np.diag([cfg.prior_sigma_m**2] * 3)
    index = {n: i for i, n in enumerate(kfs.names)}
    with pycolmap.Database.open(db_path) as db:
        for img in db.read_all_images():
            p = kfs.local[index[img.name]]
            if not np.all(np.isfinite(p)):
                continue
            prior = pycolmap.PosePrior(
                corr_data_id=img.data_id, position=p, position_covariance=cov,
                coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN,
            )
            db.write_pose_prior(prior)
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = cfg.num_threads
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = cfg.seed if cfg.seed >= 0 else -1
    seq = pycolmap.SequentialPairingOptions(overlap=cfg.sequential_overlap, quadratic_overlap=False)
    pycolmap.match_sequential(db_path, matching_options=match, pairing_options=seq, verification_options=verify, device=pycolmap.Device.cpu)
    if cfg.gnss_pair_radius_m > 0:
        spatial = pycolmap.SpatialPairingOptions(ignore_z=False, max_distance=cfg.gnss_pair_radius_m, max_num_neighbors=cfg.sequential_overlap + 2)
        pycolmap.match_spatial(db_path, matching_options=match, pairing_options=spatial, verification_options=verify, device=pycolmap.Device.cpu)


def _initial_pair(db_path: Path, kfs: _KeyFrames, cfg: ReconstructSettings) -> tuple[int, int, dict[str, Any]] | None:
    """The initial pair for the mapper (see :mod:`railsight.core.initial_pair`), or None to let COLMAP choose."""
    import pycolmap

    from railsight.core.initial_pair import PairCandidate, choose_initial_pair, forward_fraction, inlier_pixels

    if not kfs.undistorted:
        return None  # raw frames: no pinhole camera to test the pose with
    cam = kfs.camera
    k = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]])
    index = {n: i for i, n in enumerate(kfs.names)}
    with pycolmap.Database.open(db_path) as db:
        names = {img.image_id: img.name for img in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        by_pair: dict[tuple[int, int], Any] = {}
        candidates = []
        for pid, geom in zip(pair_ids, geometries):
            a, b = pid if isinstance(pid, tuple) else pycolmap.pair_id_to_image_pair(pid)
            ia, ib = index[names[a]], index[names[b]]
            baseline = float(np.linalg.norm(kfs.local[ia] - kfs.local[ib]))
            calibrated = geom.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            candidates.append(PairCandidate(a, b, len(geom.inlier_matches), baseline, calibrated, (ia + ib) / 2 / max(len(kfs.names) - 1, 1)))
            by_pair[(a, b)] = geom
        ranked = choose_initial_pair(candidates, cfg.init_min_baseline_m, cfg.init_max_baseline_m)
        for c in ranked[: cfg.init_pair_trials]:
            x1, x2 = inlier_pixels(db.read_keypoints(c.image1), db.read_keypoints(c.image2),
                                   np.asarray(by_pair[(c.image1, c.image2)].inlier_matches), COLMAP_PIXEL_OFFSET)
            fwd = forward_fraction(x1, x2, k, seed=max(cfg.seed, 0))
            if np.isfinite(fwd) and fwd >= cfg.init_min_forward:
                info = {"images": [names[c.image1], names[c.image2]], "inliers": c.inliers,
                        "baseline_m": round(c.baseline_m, 3), "forward": round(fwd, 4)}
                return c.image1, c.image2, info
    return None


def _map(db_path: Path, kf_dir: Path, out: Path, cfg: ReconstructSettings, init: tuple[int, int] | None = None) -> list[Any]:
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    if init is not None:
        opts.init_image_id1, opts.init_image_id2 = init
    opts.use_prior_position = cfg.mapper_pose_priors
    opts.use_robust_loss_on_prior_position = True
    opts.ba_refine_focal_length = cfg.refine_intrinsics
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = cfg.refine_intrinsics
    opts.mapper.abs_pose_refine_focal_length = cfg.refine_intrinsics
    opts.mapper.abs_pose_refine_extra_params = cfg.refine_intrinsics
    # A locomotive camera moves along its optical axis: the default initial-pair
    # tests (forward motion <= 0.95, triangulation angle >= 16 deg) reject every pair.
    opts.mapper.init_max_forward_motion = 0.995
    opts.mapper.init_min_tri_angle = 4.0
    opts.mapper.init_min_num_inliers = 50
    opts.min_model_size = 3
    # Speed: the GNSS priors keep the model in shape, so fewer BA iterations and
    # rarer global BAs cost little accuracy (a final global BA always runs).
    opts.ba_local_max_num_iterations = 25
    opts.ba_global_max_num_iterations = 30
    opts.ba_global_max_refinements = 2
    opts.ba_global_frames_ratio = 1.3
    opts.ba_global_points_ratio = 1.3
    opts.num_threads = cfg.num_threads
    if cfg.seed >= 0:
        opts.random_seed = cfg.seed
        opts.mapper.random_seed = cfg.seed
    out.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(db_path, kf_dir, out, opts)
    recs = [models[k] for k in sorted(models)]
    return sorted(recs, key=lambda r: -r.num_reg_images())


def _to_sim3d(t: Similarity) -> Any:
    import pycolmap

    return pycolmap.Sim3d(float(t.scale), pycolmap.Rotation3d(np.asarray(t.rotation, dtype=np.float64)), np.asarray(t.translation, dtype=np.float64))


def _centres(rec: Any) -> dict[str, NDArray[np.float64]]:
    return {img.name: np.asarray(img.projection_center(), dtype=np.float64) for img in rec.images.values() if img.has_pose}


def _tied_track(models: list[Any], kfs: _KeyFrames) -> NDArray[np.float64]:
    """The registered camera centres of all models in key-frame order (local coordinates)."""
    index = {n: i for i, n in enumerate(kfs.names)}
    centres = [(index[n], c) for rec in models for n, c in _centres(rec).items()]
    centres.sort(key=lambda ic: ic[0])
    return np.asarray([c for _, c in centres], dtype=np.float64).reshape(-1, 3)


def _align_to_gnss(rec: Any, kfs: _KeyFrames, cfg: ReconstructSettings) -> tuple[Similarity | None, float]:
    """Similarity of the model onto its GNSS camera positions (a no-op when the mapper already used the priors)."""
    index = {n: i for i, n in enumerate(kfs.names)}
    src, dst = [], []
    for name, c in _centres(rec).items():
        p = kfs.local[index[name]]
        if np.all(np.isfinite(p)):
            src.append(c)
            dst.append(p)
    if len(src) < 3:
        return None, math.nan
    try:
        fit = fit_similarity_robust(np.asarray(src), np.asarray(dst), threshold=max(10 * cfg.prior_sigma_m, 0.5), seed=max(cfg.seed, 0))
    except ValueError:
        return None, math.nan  # collinear centres: no rotation about the track axis from GNSS alone
    rec.transform(_to_sim3d(fit.transform))
    # Camera centres along a railway are nearly collinear, so the fit leaves the
    # rotation about the track axis undetermined: level it with the cameras'
    # image-down axes, which point downwards (the camera is mounted without roll).
    level = _level_about_track(rec)
    rec.transform(_to_sim3d(level))
    total = level.compose(fit.transform)
    res = np.asarray(dst) - total.apply(np.asarray(src))
    res = res[fit.inliers]
    return total, float(np.sqrt(np.mean(np.sum(res * res, axis=1))))


def _level_about_track(rec: Any) -> Similarity:
    """Rotation about the track axis (through the centroid) that turns the cameras' mean image-down axis to world down."""
    centres, downs = [], []
    for img in rec.images.values():
        if img.has_pose:
            m = np.asarray(img.cam_from_world().matrix(), dtype=np.float64)
            centres.append(np.asarray(img.projection_center(), dtype=np.float64))
            downs.append(m[1, :3])  # the camera's +y axis (image down) in world coordinates
    c = np.asarray(centres)
    centroid = c.mean(axis=0)
    _, _, vt = np.linalg.svd(c - centroid)
    axis = vt[0] / np.linalg.norm(vt[0])
    down = np.mean(downs, axis=0)
    a = down - axis * (axis @ down)
    b = np.array([0.0, 0.0, -1.0]) - axis * axis[2] * -1.0
    if np.linalg.norm(a) < 1e-6 or np.linalg.norm(b) < 1e-6:
        return Similarity()
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    angle = math.atan2(float(axis @ np.cross(a, b)), float(a @ b))
    from scipy.spatial.transform import Rotation

    r = Rotation.from_rotvec(axis * angle).as_matrix()
    return Similarity(1.0, r, centroid - r @ centroid)


# --------------------------------------------------------------------------- ground control


@dataclass
class _Obs:
    model: int
    image_id: int
    name: str
    uv: NDArray[np.float64]
    source: str  # "aruco" or "gcp_list"


@dataclass
class _Control:
    ids: list[str]
    local: dict[str, NDArray[np.float64]]  # survey coordinates minus origin
    kind: dict[str, str]
    obs: dict[str, list[_Obs]] = field(default_factory=dict)
    ignored_far: list[str] = field(default_factory=list)


def _read_control(project: Project, settings: Settings, kfs: _KeyFrames) -> _Control | None:
    from railsight.io.survey import read_survey_csv

    cfg = settings.reconstruct
    path = settings.inputs.gcps
    if not path:
        return None
    pts = read_survey_csv(project.resolve(path))
    pts = pts.of_kind("gcp", "check")
    if len(pts) == 0:
        return None
    xyz = pts.xyz() - kfs.origin
    track = kfs.track
    d = np.min(np.linalg.norm(xyz[:, None, :2] - track[None, :, :2], axis=2), axis=1)
    if np.all(d > cfg.max_gnss_offset_m):
        raise InputError(
            f"{project.resolve(path)}: the control points lie {np.min(d) / 1000:.1f} km or more from the GNSS track",
            hint=f"the survey is probably in another CRS than the project's {settings.project.crs}; convert it or fix project.crs",
        )
    ctl = _Control([], {}, {})
    for i, pid in enumerate(pts.id.tolist()):
        if d[i] > cfg.gcp_max_distance_m:
            ctl.ignored_far.append(pid)
            continue
        ctl.ids.append(pid)
        ctl.local[pid] = xyz[i]
        ctl.kind[pid] = str(pts.kind[i])
    return ctl


def _read_gcp_list(project: Project, settings: Settings, kfs: _KeyFrames, ctl: _Control | None) -> list[tuple[str, str, NDArray[np.float64], NDArray[np.float64]]]:
    """ODM observations as (gcp id, image name, uv, local xyz); image names must be key frames."""
    from pyproj import CRS, Transformer

    from railsight.io.survey import read_odm_gcp_list

    if not settings.inputs.gcp_list:
        return []
    path = project.resolve(settings.inputs.gcp_list)
    obs = read_odm_gcp_list(path)
    by_base = {Path(n).name: n for n in kfs.names}
    known = set(kfs.names)
    out = []
    x, y, z = np.asarray(obs.geo_x), np.asarray(obs.geo_y), np.asarray(obs.geo_z)
    if CRS.from_user_input(obs.crs) != CRS.from_user_input(settings.project.crs):
        tr = Transformer.from_crs(obs.crs, settings.project.crs, always_xy=True)
        x, y = tr.transform(x, y)
    bad = []
    for i in range(len(obs)):
        name = str(obs.image[i])
        image = name if name in known else by_base.get(Path(name).name)
        if image is None:
            bad.append(name)
            continue
        gid = str(obs.gcp_name[i]) or f"gcp_list_{x[i]:.3f}_{y[i]:.3f}"
        local = np.array([x[i], y[i], z[i]]) - kfs.origin
        out.append((gid, image, np.array([float(obs.im_x[i]), float(obs.im_y[i])]), local))
    if bad:
        raise InputError(
            f"{path}: names {len(set(bad))} image(s) that are not key frames, e.g. {sorted(set(bad))[0]!r}",
            hint="gcp_list.txt must name images of keyframes/images (pixels of the undistorted key frames)",
        )
    return out


def _detect_targets(kf_dir: Path, models: list[Any], settings: Settings, progress: Progress) -> list[tuple[str, _Obs]]:
    import cv2

    from railsight.core.targets import detect_aruco

    spec = settings.inputs.gcp_targets
    if spec.type != "aruco":
        return []
    found: list[tuple[str, _Obs]] = []
    items = [(m, img) for m, rec in enumerate(models) for img in rec.images.values() if img.has_pose]
    progress.start(len(items), "detecting targets")
    for m, img in items:
        gray = cv2.imread(str(kf_dir / img.name), cv2.IMREAD_GRAYSCALE)
        mask_img = cv2.imread(str(kf_dir / "masks" / (Path(img.name).name + ".png")), cv2.IMREAD_GRAYSCALE)
        mask = mask_img > 127 if mask_img is not None and gray is not None and mask_img.shape == gray.shape else None
        if gray is not None:
            for det in detect_aruco(gray, spec.dictionary, mask=mask):
                # OpenCV puts pixel centres at integers, COLMAP (whose model and
                # keypoints these detections meet) at +0.5: shift into COLMAP's convention.
                found.append((str(det.id), _Obs(m, img.image_id, img.name, det.center + COLMAP_PIXEL_OFFSET, "aruco")))
        progress.advance()
    return found


def _camera_arrays(rec: Any, image_id: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    img = rec.images[image_id]
    k = np.asarray(rec.cameras[img.camera_id].calibration_matrix(), dtype=np.float64)
    m = np.asarray(img.cam_from_world().matrix(), dtype=np.float64)
    return k, m[:, :3], m[:, 3]


def _triangulate(models: list[Any], obs: list[_Obs], max_px: float) -> tuple[NDArray[np.float64] | None, float, int]:
    if len(obs) < 2:
        return None, math.nan, len(obs)
    ks, rs, ts = [], [], []
    for o in obs:
        k, r, t = _camera_arrays(models[o.model], o.image_id)
        ks.append(k)
        rs.append(r)
        ts.append(t)
    tri = triangulate_point(ks, rs, ts, np.asarray([o.uv for o in obs]), max_error_px=max_px)
    if tri is None:
        return None, math.nan, len(obs)
    return tri.xyz, tri.rms_px, int(tri.inliers.sum())


def _gcp_bundle_adjustment(
    models: list[Any], control: dict[str, NDArray[np.float64]], obs: dict[str, list[_Obs]], kfs: _KeyFrames, cfg: ReconstructSettings,
    estimate_shift: bool = True, timing: _Timing | None = None, corr: _Corrections | None = None,
) -> dict[str, Any]:
    """Adjust each model with the GCPs as fixed control, GNSS centres as priors; write poses and points back.

    pycolmap 4.2.1 cannot add the GCP observations to images that already have
    points2D, so the adjustment runs in :func:`railsight.core.gcp_adjust.adjust_bundle`
    on arrays read from the model.  Only ``gcp`` points may be in ``control``.
    """
    import pycolmap

    from railsight.core.gcp_adjust import adjust_bundle

    index = {n: i for i, n in enumerate(kfs.names)}
    report: dict[str, Any] = {}
    for m, rec in enumerate(models):
        t0 = time.time()
        image_ids = sorted(i for i in rec.reg_image_ids())
        cams = [rec.cameras[rec.images[i].camera_id] for i in image_ids]
        if any(c.model_name not in ("PINHOLE", "SIMPLE_PINHOLE") for c in cams):
            # The adjustment models no lens distortion: raw (distorted) frames are not adjusted.
            report[str(m)] = {"skipped": "the camera model has distortion parameters; only undistorted key frames are adjusted"}
            continue
        cam_of = {iid: j for j, iid in enumerate(image_ids)}
        ks = np.asarray([c.calibration_matrix() for c in cams], dtype=np.float64)
        rots, trans = [], []
        for iid in image_ids:
            mat = np.asarray(rec.images[iid].cam_from_world().matrix(), dtype=np.float64)
            rots.append(mat[:, :3])
            trans.append(mat[:, 3])
        gnss = np.asarray([kfs.local[index[rec.images[i].name]] for i in image_ids], dtype=np.float64)
        # GNSS shift parameter, as in a combined GNSS/GCP block adjustment: the camera
        # positions may share an offset (mostly along the track: 8 m/s x 12 ms of clock
        # sync is 10 cm at 30 km/h) that the GCPs, now defining the datum, reveal.  The
        # priors then hold the shape of the path, not its offset.
        centres = np.asarray([rec.images[i].projection_center() for i in image_ids], dtype=np.float64)
        design, p_prior, p_sigma, p_start, sigma_m = None, None, None, None, cfg.prior_sigma_m
        if timing is not None and corr is not None:
            # The clock (and an unknown lever arm) are unknowns of the adjustment: every GNSS
            # prior moves along the trajectory by velocity x dt.  They start from the fit to
            # the GCP-tied cameras; their priors stay ingest's (a correction of 0 +- sigma).
            kf = np.asarray([index[rec.images[i].name] for i in image_ids], dtype=np.int64)
            gnss, design = _corrected_gnss(timing, kf, corr.params)
            p_prior, p_sigma = -corr.params, corr.prior_sigma
            p_start = np.zeros_like(corr.params)  # from the fit, not from ingest's (possibly seconds off) clock
            sigma_m = corr.gnss_sigma_m  # fitted to the GCPs, not assumed
        known = np.all(np.isfinite(gnss), axis=1)
        # What the clock and lever arm leave of a common offset (a GNSS datum or antenna
        # phase-centre offset against the survey: seen 4 cm in height) goes as a shift.
        shift = np.median(centres[known] - gnss[known], axis=0) if estimate_shift and known.sum() >= 3 else np.zeros(3)
        gnss = gnss + shift
        # Tie points with their observations (track length >= 2 by construction of the model).
        pids = sorted(rec.point3D_ids())
        if cfg.adjust_max_points and len(pids) > cfg.adjust_max_points:
            # Longest tracks tie the most cameras together per unknown.
            lengths = np.asarray([rec.points3D[p].track.length() for p in pids])
            keep = np.sort(np.argsort(-lengths, kind="stable")[: cfg.adjust_max_points])
            pids = [pids[i] for i in keep]
        xyz = np.asarray([rec.points3D[p].xyz for p in pids], dtype=np.float64).reshape(-1, 3)
        oc, op, ouv = [], [], []
        for j, pid in enumerate(pids):
            for el in rec.points3D[pid].track.elements:
                oc.append(cam_of[el.image_id])
                op.append(j)
                ouv.append(rec.images[el.image_id].points2D[el.point2D_idx].xy)
        gids = sorted(control)
        gc, gp, guv = [], [], []
        for g_index, gid in enumerate(gids):
            for o in obs.get(gid, []):
                if o.model == m and o.image_id in cam_of:
                    gc.append(cam_of[o.image_id])
                    gp.append(g_index)
                    guv.append(o.uv)
        if not gc:
            report[str(m)] = {"skipped": "no GCP observation in this model"}
            continue
        try:
            res = adjust_bundle(
                ks, np.asarray(rots), np.asarray(trans), xyz, oc, op, np.asarray(ouv).reshape(-1, 2),
                gnss_centres=gnss, gcp_xyz=np.asarray([control[g] for g in gids]).reshape(-1, 3),
                gcp_obs_camera=gc, gcp_obs_point=gp, gcp_obs_uv=np.asarray(guv).reshape(-1, 2),
                gnss_design=design, param_prior=p_prior, param_sigma=p_sigma, param_start=p_start,
                tie_sigma_px=cfg.tie_sigma_px, prior_sigma_m=sigma_m, gcp_sigma_px=cfg.gcp_sigma_px,
                loss_scale=cfg.adjust_loss_scale, max_nfev=cfg.adjust_max_iterations,
            )
        except ValueError as exc:
            report[str(m)] = {"skipped": str(exc)}
            continue
        if not (np.isfinite(res.tie_rms_px) and res.tie_rms_px <= max(3.0 * res.tie_rms_px_before, 2.0)):
            # A diverged solve (bad start, e.g. a wrong GCP similarity) must not replace the model.
            report[str(m)] = {**res.to_dict(), "skipped": f"rejected: tie reprojection {res.tie_rms_px:.3g} px after vs {res.tie_rms_px_before:.3g} px before"}
            continue
        for j, iid in enumerate(image_ids):
            r = res.rotations[j]
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(r), -r @ res.centres[j])
            img = rec.images[iid]
            img.frame.set_cam_from_world(img.camera_id, pose)
        for j, pid in enumerate(pids):
            rec.points3D[pid].xyz = res.points[j]
        if len(pids) < rec.num_points3D():
            # The points left out follow the new poses: points-only BA with every pose fixed.
            _refine_points_only(rec, cfg)
        rec.update_point_3d_errors()
        report[str(m)] = {
            **res.to_dict(), "control_points": len({gids[i] for i in gp}), "control_observations": len(gc),
            "tie_points": len(pids), "cameras": len(image_ids), "gnss_shift_m": [round(float(v), 4) for v in shift],
            "gnss_sigma_m": _num(sigma_m), "seconds": round(time.time() - t0, 3),
        }
        if design is not None:
            report[str(m)]["corrections_delta"] = [float(v) for v in res.params]
    return report


@dataclass
class _Corrections:
    """The GNSS corrections fitted to the GCP-tied cameras: clock per video, then (lever arm unknown) right, up."""

    params: NDArray[np.float64]
    sigma: NDArray[np.float64]
    prior_sigma: NDArray[np.float64]
    gnss_sigma_m: float
    rms_m: float
    prior_rms_m: float
    n_videos: int

    def to_dict(self, timing: _Timing) -> dict[str, Any]:
        """georef.json's account: per video the final offset, its sigma, its source and the prior."""
        clocks = [
            {
                "clock_offset_s": timing.prior_s[v] + float(self.params[v]),
                "clock_sigma_s": _num(float(self.sigma[v])),
                "clock_source": "gcp_adjustment",
                "clock_correction_s": round(float(self.params[v]), 5),
                "clock_prior_s": timing.prior_s[v],
                "clock_prior_sigma_s": timing.prior_sigma_s[v],
                "clock_prior_source": timing.prior_source[v],
            }
            for v in range(self.n_videos)
        ]
        out: dict[str, Any] = {
            "clocks": clocks, "gnss_sigma_m": _num(self.gnss_sigma_m), "gnss_rms_m": _num(self.rms_m),
            "gnss_rms_uncorrected_m": _num(self.prior_rms_m), "lever_arm_source": timing.lever_source,
            "lever_arm_applied_m": timing.lever_arm_m,
        }
        if timing.estimate_lever:
            k = self.n_videos
            out["lever_arm_estimate_m"] = {
                "right": round(float(self.params[k]), 4), "up": round(float(self.params[k + 1]), 4),
                "forward": round(float(self.params[k + 2]), 4),
                "right_sigma": _num(float(self.sigma[k])), "up_sigma": _num(float(self.sigma[k + 1])),
                "forward_sigma": _num(float(self.sigma[k + 2])),
                "note": "added to the arm applied by ingest; the forward part separates from the clock only where the speed varies",
            }
        return out


def _clock_prior_sigma(timing: _Timing) -> NDArray[np.float64]:
    # A prior without a stated sigma (a hand-set offset) is held loosely: 1 s.
    return np.asarray([sg if sg > 0 else 1.0 for sg in timing.prior_sigma_s], dtype=np.float64)


def _fit_corrections(models: list[Any], kfs: _KeyFrames, timing: _Timing, cfg: ReconstructSettings) -> _Corrections:
    """Fit the clock offsets, the lever arm (when unknown) and the GNSS sigma to the cameras as the GCPs placed them."""
    from railsight.core.georef import fit_gnss_offsets

    index = {n: i for i, n in enumerate(kfs.names)}
    idx, centres = [], []
    for rec in models:
        for name, c in _centres(rec).items():
            idx.append(index[name])
            centres.append(c)
    ii = np.asarray(idx, dtype=np.int64)
    prior = _clock_prior_sigma(timing)
    fit = fit_gnss_offsets(
        np.asarray(centres), timing.times[ii], timing.video[ii], timing.trajectories, prior,
        right=timing.right[ii] if timing.estimate_lever else None,
        # The forward part too: at a varying speed it is no clock shift (8 m at +-8 % speed: 0.6 m).
        forward=timing.forward[ii] if timing.estimate_lever else None, lever_sigma_m=cfg.lever_arm_sigma_m,
        min_sigma_m=cfg.gnss_sigma_min_m,
    )
    nv = len(timing.trajectories)
    if timing.estimate_lever:
        # Parameter order of core.georef.gnss_design: clocks, right, up, forward.
        params = np.concatenate([fit.clock_s, fit.lever_m[[1, 2, 0]]])
        sigma = np.concatenate([fit.clock_sigma_s, fit.lever_sigma_m[[1, 2, 0]]])
        prior_all = np.concatenate([prior, [cfg.lever_arm_sigma_m] * 3])
    else:
        params, sigma, prior_all = fit.clock_s.copy(), fit.clock_sigma_s.copy(), prior
    return _Corrections(params, sigma, prior_all, fit.gnss_sigma_m, fit.rms_m, fit.prior_rms_m, nv)


def _lever_unknown(why: str) -> ProcessingError:
    return ProcessingError(
        f"the lever arm is unknown (ingest applied none) and {why}: too few to estimate it (3 GCPs along the track needed)",
        hint="set inputs.lever_arm_m (forward, right, up of the camera from the GNSS antenna) in railsight.yaml, or survey more GCPs",
    )


def _clock_unknown(why: str) -> ProcessingError:
    return ProcessingError(
        f"ingest found no source for the clock offset (clock_source {GCP_PENDING}: a provisional clock) and {why}: "
        "the GCPs cannot fix it (3 GCPs along the driven track needed)",
        hint="set ingest.clock_offset_s (GNSS UTC POSIX seconds at video time 0) and ingest.clock_offset_sigma_s in railsight.yaml, "
        "or survey GCPs along the track",
    )


def _check_agreement(corr: _Corrections, timing: _Timing, cfg: ReconstructSettings) -> None:
    """Stop when the GCP-tied cameras sit metres from their corrected GNSS positions: such a result must never look finished."""
    if corr.rms_m > cfg.gcp_gnss_max_rms_m:
        raise ProcessingError(
            f"the GCPs and the GNSS disagree by {corr.rms_m:.2f} m RMS even after fitting the clock offset "
            f"({corr.params[0]:+.3f} s to ingest's), {'the lever arm, ' if timing.estimate_lever else ''}and the GNSS weight to the GCPs",
            hint="check the survey's CRS and GCP ids, which GNSS log goes with the video, and inputs.lever_arm_m; set ingest.clock_offset_s "
            f"if the sync is far off (reconstruct.gcp_gnss_max_rms_m, now {cfg.gcp_gnss_max_rms_m:g} m, only for a GNSS known to be this poor)",
        )


def _corrected_gnss(timing: _Timing, kf: NDArray[np.int64], params: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """GNSS camera positions of key frames ``kf`` under the corrections, and the design matrix of the corrections there."""
    from railsight.core.georef import gnss_design

    nv = len(timing.trajectories)
    pos = np.zeros((len(kf), 3))
    vel = np.zeros((len(kf), 3))
    vid = timing.video[kf]
    for v, tr in enumerate(timing.trajectories):
        m = vid == v
        if m.any():
            pos[m], vel[m] = tr.at(timing.times[kf][m] + params[v])
    right = timing.right[kf] if timing.estimate_lever else None
    forward = timing.forward[kf] if timing.estimate_lever else None
    if right is not None and forward is not None:
        pos = pos + params[nv] * right + params[nv + 2] * forward
        pos[:, 2] += params[nv + 1]
    return pos, gnss_design(vel, vid, nv, right, forward)


def _refine_points_only(rec: Any, cfg: ReconstructSettings) -> None:
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = False
    opts.refine_principal_point = False
    opts.refine_extra_params = False
    opts.print_summary = False
    # Ceres on several threads sums in a varying order: the points then differ in
    # their last bits from run to run; one thread (num_threads: 1) repeats exactly.
    opts.ceres.solver_options.num_threads = cfg.num_threads
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
        config.set_constant_rig_from_world_pose(rec.images[image_id].frame_id)
    for cam_id in rec.cameras:
        config.set_constant_cam_intrinsics(cam_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.UNSPECIFIED)
    pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()


# --------------------------------------------------------------------------- run


_CLOCK_KEYS = (
    "clock_offset_s", "clock_sigma_s", "clock_source", "clock_prior_s", "clock_prior_sigma_s", "clock_prior_source",
    "clocks", "lever_arm_source", "lever_arm_estimate_m", "gnss_sigma_m",
)


def _clock_account(timing: _Timing | None, corr: _Corrections | None) -> dict[str, Any]:
    """The final clock offset (first video; ``clocks``: every video), its sigma and source, the lever arm and GNSS sigma."""
    if timing is None:
        return {}
    if corr is None:
        # Not fitted to GCPs (too few along the track): ingest's offset stands.
        clocks = [
            {"clock_offset_s": timing.prior_s[v], "clock_sigma_s": timing.prior_sigma_s[v], "clock_source": timing.prior_source[v],
             "clock_prior_s": timing.prior_s[v], "clock_prior_sigma_s": timing.prior_sigma_s[v], "clock_prior_source": timing.prior_source[v]}
            for v in range(len(timing.trajectories))
        ]
        return {**clocks[0], "clocks": clocks, "lever_arm_source": timing.lever_source}
    acc = corr.to_dict(timing)
    first = {k: v for k, v in acc["clocks"][0].items() if k != "clock_correction_s"}
    return {**first, **acc}


def _georeferenced_by(gcp_report: dict[str, Any]) -> str:
    adjusted = any("skipped" not in r for r in (gcp_report.get("bundle_adjustment") or {}).values())
    base = "gcp" if gcp_report.get("similarity") else "gnss"
    return base + "+gcp_ba" if adjusted else base


@dataclass
class ReconstructInputs:
    """What the stage reads, checked: key frames, control points, ODM observations, and warnings about them."""

    keyframes: _KeyFrames
    control: _Control | None
    gcp_list: list[tuple[str, str, NDArray[np.float64], NDArray[np.float64]]]
    warnings: list[str]


def read_inputs(project: Project, settings: Settings) -> ReconstructInputs:
    """Read and check the stage's inputs before any work (so bad input fails in seconds).

    Raises
    ------
    ProjectError
        keyframes has not run, or its images are missing.
    ProcessingError
        Too few key frames, or too few with a GNSS position.
    InputError
        The survey lies far from the GNSS track (another CRS), or gcp_list.txt
        names images that are not key frames.
    """
    cfg = settings.reconstruct
    kfs = _read_keyframes(project, cfg)
    ctl = _read_control(project, settings, kfs)
    odm = _read_gcp_list(project, settings, kfs, ctl)
    warnings = []
    if ctl is not None and ctl.ignored_far:
        warnings.append(
            f"{len(ctl.ignored_far)} control point(s) lie more than {cfg.gcp_max_distance_m:g} m from the GNSS track and were ignored: "
            + ", ".join(ctl.ignored_far[:10])
        )
    return ReconstructInputs(kfs, ctl, odm, warnings)


def run(project: Project, settings: Settings, progress: Progress) -> StageResult:
    """Reconstruct and georeference the key frames; see the module docstring.

    In a project mapped in chunks the pipeline gathers the chunks' models
    instead (:mod:`railsight.stages.merge.reconstruct`).
    """
    import pycolmap

    started = time.time()
    cfg = settings.reconstruct
    kf_dir = project.stage_dir("keyframes")
    checked = read_inputs(project, settings)
    kfs, ctl, odm = checked.keyframes, checked.control, checked.gcp_list
    warnings = list(checked.warnings)
    timing = _read_timing(project, kfs)
    if timing is not None and timing.estimate_lever and ctl is None and not odm:
        raise _lever_unknown("the project has no GCPs (inputs.gcps)")  # before minutes of mapping
    if timing is not None and timing.clock_pending and ctl is None and not odm:
        raise _clock_unknown("the project has no GCPs (inputs.gcps)")
    if cfg.seed >= 0:
        pycolmap.set_random_seed(cfg.seed)
    # COLMAP logs every image and pair through glog (thousands of lines on stderr):
    # only its warnings, unless railsight itself is asked for debug output.
    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.DEBUG) else 1
    out_dir = project.stage_dir("reconstruction")
    with atomic_dir(out_dir) as tmp:
        work = tmp / "work"
        work.mkdir()
        db_path = work / "database.db"
        progress.start(None, "features and matching")
        t0 = time.time()
        _features_and_matches(db_path, kf_dir, kfs, cfg, work)
        t_match = time.time() - t0
        progress.start(None, "incremental mapping")
        t0 = time.time()
        init = _initial_pair(db_path, kfs, cfg)
        models = _map(db_path, kf_dir, work / "mapper", cfg, init[:2] if init else None)
        t_map = time.time() - t0
        if not models:
            raise ProcessingError(
                f"no model could be built from the {len(kfs.names)} key frames (too few matches between them)",
                hint="check the key-frame overlap (keyframes.overlap) and the masks",
            )
        gnss_fits = []
        for rec in models:
            t, rms = _align_to_gnss(rec, kfs, cfg)
            gnss_fits.append({"transform": t.to_dict() if t else None, "rmse_m": _num(rms), "registered": rec.num_reg_images()})
            if not (rms <= max(10 * cfg.prior_sigma_m, 0.5)):
                warnings.append(
                    f"a model of {rec.num_reg_images()} key frames departs from its GNSS positions by {rms:.2f} m RMS: "
                    "its geometry is probably wrong (check the key-frame overlap and reconstruct.init_* settings)"
                )
        registered = sorted({img.name for rec in models for img in rec.images.values() if img.has_pose})
        unregistered = [n for n in kfs.names if n not in set(registered)]
        if len(models) > 1:
            warnings.append(
                f"{len(models)} partial models (sizes {', '.join(str(r.num_reg_images()) for r in models)}); "
                "each is tied to the GNSS track in the same local frame and written as sparse/<i>"
            )
        if unregistered:
            warnings.append(f"{len(unregistered)} of {len(kfs.names)} key frames not registered: " + ", ".join(unregistered[:10]))

        # Ground control.
        gcp_report: dict[str, Any] = {"detected": {}, "similarity": None, "residuals": {}, "bundle_adjustment": None, "rejected": []}
        corr: _Corrections | None = None
        check_rows: list[tuple[str, float, float, float]] = []
        timings_extra: dict[str, float] = {}
        gcp_rmse = math.nan
        control_local: dict[str, NDArray[np.float64]] = {}
        kind: dict[str, str] = {}
        obs: dict[str, list[_Obs]] = {}
        if ctl is not None:
            control_local.update(ctl.local)
            kind.update(ctl.kind)
        if ctl is not None or odm:
            t0 = time.time()
            name_to_obs = {img.name: (m, img.image_id) for m, rec in enumerate(models) for img in rec.images.values() if img.has_pose}
            for gid, o in _detect_targets(kf_dir, models, settings, progress):
                if gid in control_local:
                    obs.setdefault(gid, []).append(o)
            for gid, image, uv, local in odm:
                if image not in name_to_obs:
                    continue
                control_local.setdefault(gid, local)
                kind.setdefault(gid, "gcp")
                m, iid = name_to_obs[image]
                obs.setdefault(gid, []).append(_Obs(m, iid, image, uv, "gcp_list"))
            gcp_report["detected"] = {gid: len(v) for gid, v in sorted(obs.items())}
            gcp_ids = [g for g in control_local if kind.get(g) == "gcp"]
            src, dst, used = [], [], []
            for gid in gcp_ids:
                xyz, rms_px, n = _triangulate(models, obs.get(gid, []), cfg.gcp_max_reproj_px)
                if xyz is not None:
                    src.append(xyz)
                    dst.append(control_local[gid])
                    used.append(gid)
            inlier_ids: list[str] = list(used)
            if len(used) >= 3:
                # GCPs are the survey's truth: they are checked only against each other
                # (leave-one-out), never rejected as a set for disagreeing with the GNSS.
                from railsight.core.georef import reject_gcp_outliers, umeyama

                s_arr, d_arr = np.asarray(src), np.asarray(dst)
                loo = reject_gcp_outliers(s_arr, d_arr, factor=cfg.gcp_outlier_factor, min_m=cfg.gcp_ransac_m)
                outliers = [used[i] for i, _ in loo.rejected]
                for i, r_m in loo.rejected:
                    warnings.append(
                        f"GCP {used[i]} disagrees with the other GCPs by {r_m:.3f} m (leave-one-out; they agree to {loo.scale:.3f} m) "
                        "and was left out: check its survey coordinates and its target id"
                    )
                try:
                    transform = umeyama(s_arr[loo.inliers], d_arr[loo.inliers])
                except ValueError:
                    transform = None
                    warnings.append("the triangulated GCPs are collinear; the model keeps its GNSS georeferencing")
                if transform is not None:
                    sim = _to_sim3d(transform)
                    for rec in models:
                        rec.transform(sim)
                    kfs.tied = _tied_track(models, kfs)
                    inlier_ids = [g for g, ok in zip(used, loo.inliers) if ok]
                    gcp_report["similarity"] = {
                        **transform.to_dict(), "inliers": inlier_ids, "outliers": outliers,
                        "leave_one_out_m": {g: _num(r) for g, r in zip(used, loo.loo_residuals)},
                    }
                gcp_report["rejected"] = [{"id": used[i], "leave_one_out_m": round(r_m, 4), "others_agree_m": _num(loo.scale)} for i, r_m in loo.rejected]
            elif ctl is not None:
                warnings.append(f"only {len(used)} GCP(s) seen in two or more registered key frames: no GCP similarity, the GNSS georeferencing stays")
            inside_gcps = sum(kfs.drove_past(control_local[g]) for g in inlier_ids)
            # The clock, the lever arm and the GNSS weight are fitted to the GCPs when the GCPs
            # define the datum where the train drove (on the demo, 2 such GCPs and one far
            # ahead gave a 7 cm wrong shift).
            fit_ok = (
                timing is not None and cfg.gnss_shift_min_gcps > 0 and gcp_report["similarity"] is not None
                and inside_gcps >= cfg.gnss_shift_min_gcps
            )
            if timing is not None and timing.estimate_lever and not (fit_ok and inside_gcps >= 3):
                raise _lever_unknown(f"only {inside_gcps} GCP(s) along the driven track tie the model")
            if timing is not None and timing.clock_pending and not fit_ok:
                raise _clock_unknown(f"only {inside_gcps} GCP(s) along the driven track tie the model")
            if fit_ok:
                corr = _fit_corrections(models, kfs, timing, cfg)
                gcp_report["gnss_prefit"] = corr.to_dict(timing)
                _check_agreement(corr, timing, cfg)  # no adjustment mends metres
            # One GCP already helps: the GNSS priors in the adjustment fix the datum, the GCPs correct it locally.
            # Check points never enter: inlier_ids holds only kind "gcp".
            if cfg.gcp_bundle_adjustment and inlier_ids:
                progress.start(None, "bundle adjustment with GCPs")
                t_ba = time.time()
                shift_ok = cfg.gnss_shift_min_gcps > 0 and gcp_report["similarity"] is not None and inside_gcps >= cfg.gnss_shift_min_gcps
                gcp_report["gnss_shift_estimated"] = shift_ok
                gcp_report["bundle_adjustment"] = _gcp_bundle_adjustment(
                    models, {g: control_local[g] for g in inlier_ids}, obs, kfs, cfg, estimate_shift=shift_ok,
                    timing=timing, corr=corr,
                )
                if corr is not None:
                    # The adjustment refined the corrections (of the largest model, which is listed first).
                    delta = next((r.get("corrections_delta") for r in gcp_report["bundle_adjustment"].values() if "corrections_delta" in r), None)
                    if delta is not None:
                        adjusted = corr.params + np.asarray(delta)
                        # The sigmas: the same fit on the adjusted cameras (which the priors pulled
                        # towards the GNSS, so its GNSS sigma would read low: the fitted one stays).
                        final = _fit_corrections(models, kfs, timing, cfg)
                        gcp_report["corrections_refit"] = [round(float(v), 5) for v in final.params]
                        corr = _Corrections(adjusted, final.sigma, corr.prior_sigma, corr.gnss_sigma_m, final.rms_m, corr.prior_rms_m, corr.n_videos)
                timings_extra["gcp_adjustment_s"] = round(time.time() - t_ba, 3)
                for m, rep in gcp_report["bundle_adjustment"].items():
                    if "skipped" in rep:
                        warnings.append(f"GCP bundle adjustment of model {m} skipped: {rep['skipped']}")
            # GCP residuals after everything: re-triangulate in the final model.  As for
            # check points, the RMSE is over those the train drove past: one ahead of the
            # last key frame is triangulated from a few distant, nearly collinear views.
            res = []
            for gid in inlier_ids:
                xyz, rms_px, n = _triangulate(models, obs.get(gid, []), cfg.gcp_max_reproj_px)
                if xyz is not None:
                    d = xyz - control_local[gid]
                    inside = kfs.drove_past(control_local[gid])
                    if inside:
                        res.append(d)
                    gcp_report["residuals"][gid] = {"dE": d[0], "dN": d[1], "dh": d[2], "views": n, "rms_px": _num(rms_px), "inside": inside}
            gcp_rmse = _rms(np.asarray(res)) if res else math.nan
            for gid in sorted(g for g in control_local if kind.get(g) == "check"):
                xyz, rms_px, n = _triangulate(models, obs.get(gid, []), cfg.gcp_max_reproj_px)
                if xyz is not None:
                    d = xyz - control_local[gid]
                    inside = kfs.drove_past(control_local[gid])
                    check_rows.append((gid, float(d[0]), float(d[1]), float(d[2]), inside))
            gcp_report["seconds"] = round(time.time() - t0, 3)
            if corr is not None and timing is not None:
                _check_agreement(corr, timing, cfg)
        # The accuracy of the mapped corridor: check points the train drove past.
        # Those ahead of the last key frame (seen only from afar) are listed apart.
        inside_rows = [r[1:4] for r in check_rows if r[4]]
        outside_rows = [r[1:4] for r in check_rows if not r[4]]
        check_rmse = _rms(np.asarray(inside_rows)) if inside_rows else math.nan
        check_rmse_outside = _rms(np.asarray(outside_rows)) if outside_rows else math.nan

        # Outputs.
        sparse = tmp / "sparse"
        for m, rec in enumerate(models):
            d = sparse / str(m)
            d.mkdir(parents=True)
            rec.write_binary(str(d))
        xyz_all, rgb_all = [], []
        for rec in models:
            for p in rec.points3D.values():
                xyz_all.append(p.xyz)
                rgb_all.append(p.color)
        xyz_abs = (np.asarray(xyz_all, dtype=np.float64).reshape(-1, 3) + kfs.origin) if xyz_all else np.zeros((0, 3))
        write_ply(tmp / "sparse.ply", xyz_abs, np.asarray(rgb_all, dtype=np.uint8).reshape(-1, 3),
                  comments=[f"crs {settings.project.crs}", "coordinates absolute (origin already added)"])
        reproj = [rec.compute_mean_reprojection_error() for rec in models]
        weights = [rec.compute_num_observations() for rec in models]
        reprojection_px = float(np.average(reproj, weights=weights)) if sum(weights) else math.nan
        gnss_res = []
        index = {n: i for i, n in enumerate(kfs.names)}
        for rec in models:
            for name, c in _centres(rec).items():
                p = kfs.local[index[name]]
                if np.all(np.isfinite(p)):
                    gnss_res.append(c - p)
        georef = {
            "crs": settings.project.crs,
            "origin": kfs.origin.tolist(),
            "model_coordinates": "local: project CRS minus origin (metres)",
            "gnss_alignment": gnss_fits,
            "gcp": gcp_report,
            "transform": gcp_report["similarity"] or (gnss_fits[0]["transform"] if gnss_fits else None),
            "residuals": gcp_report["residuals"],
            "georeferenced_by": _georeferenced_by(gcp_report),
            **_clock_account(timing, corr),
        }
        (tmp / "georef.json").write_text(json.dumps(georef, indent=2, default=float) + "\n", encoding="utf-8")
        rows = ([gid, f"{de:.4f}", f"{dn:.4f}", f"{dh:.4f}", "yes" if inside else "no"] for gid, de, dn, dh, inside in check_rows)
        (tmp / "checkpoints.csv").write_text(csv_text(CHECKPOINT_COLUMNS, rows), encoding="utf-8")
        (tmp / "unregistered.txt").write_text("".join(f"{n}\n" for n in unregistered), encoding="utf-8")
        seconds = time.time() - started
        summary = {
            "registered": len(registered),
            "total": len(kfs.names),
            "registered_fraction": round(len(registered) / len(kfs.names), 4),
            "models": [r.num_reg_images() for r in models],
            "points": int(sum(r.num_points3D() for r in models)),
            "reprojection_px": _num(reprojection_px),
            "gcp_rmse_m": _num(gcp_rmse),
            "gcps_used": len(gcp_report["residuals"]),
            "checkpoint_rmse_m": _num(check_rmse),
            "checkpoints": len(inside_rows),
            "checkpoint_rmse_beyond_track_m": _num(check_rmse_outside),
            "checkpoints_beyond_track": len(outside_rows),
            # Against the GNSS positions as corrected (clock, lever arm) when they were fitted to the GCPs.
            "gnss_rmse_m": _num(corr.rms_m if corr is not None else _rms(np.asarray(gnss_res))),
            "gnss_rmse_uncorrected_m": _num(_rms(np.asarray(gnss_res))),
            "georeferenced_by": georef["georeferenced_by"],
            **{k: georef[k] for k in _CLOCK_KEYS if k in georef},
            "gcps_rejected": gcp_report["rejected"],
            "seconds": round(seconds, 3),
            "seconds_per_keyframe": round(seconds / len(kfs.names), 4),
            "initial_pair": init[2] if init else None,
            "timings": {"features_matching_s": round(t_match, 3), "mapping_s": round(t_map, 3), **timings_extra},
        }
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
        shutil.rmtree(work, ignore_errors=True)
    return StageResult(outputs=[out_dir], warnings=warnings, summary=summary)


def _inputs(project: Project, settings: Settings) -> list[Path]:
    paths = []
    for p in (settings.inputs.gcps, settings.inputs.gcp_list):
        if p:
            paths.append(project.resolve(p))
    return paths


STAGE = Stage(
    name="reconstruct",
    folder="reconstruction",
    section="reconstruct",
    # chunks: in a project mapped in chunks, the chunks' models are gathered.
    after=("keyframes", "chunks"),
    inputs=_inputs,
    run=run,
    # A model is only georeferenced through GNSS positions of the key frames (GCPs then refine it).
    needs=("ingest",),
    needs_reason="{reason}; a reconstruction could not be georeferenced",
    merge=merge_hook("railsight.stages.merge.reconstruct"),
)
