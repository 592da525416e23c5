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

``reconstruct.method: posed`` replaces steps 1-4: KLT tracks between the key
frames (:mod:`railsight.core.klt_tracks`), every pose from the GNSS position,
the heading and one camera mounting estimated from the images, the tracks
triangulated with those poses and bundle-adjusted with the GNSS centres as
priors (:mod:`railsight.core.posed_mapping`); steps 5-6 run unchanged.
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
from railsight.core.georef import (
    ClockModel,
    CorrectionParams,
    GcpTieParams,
    GnssCorrections,
    Similarity,
    corrected_positions,
    fit_corrections,
    fit_similarity_robust,
    level_about_track,
    tie_to_gcps,
    triangulate_point,
    within_track_span,
)
from railsight.core.metrics import rms_3d
from railsight.core.timesync import GCP_PENDING
from railsight.errors import InputError, ParameterError, ProcessingError, ProjectError
from railsight.io.atomic import atomic_dir
from railsight.io.colmap_model import COLMAP_PIXEL_OFFSET, write_ply
from railsight.io.products.frames import read_frames
from railsight.io.products.keyframes import read_keyframes
from railsight.io.products.reconstruction import (
    CheckpointRow,
    Georef,
    ReconstructionSummary,
    summary_number,
    write_checkpoints,
    write_georef,
    write_summary,
)
from railsight.pipeline import Progress, Stage, StageResult, merge_hook
from railsight.project import Project

log = logging.getLogger(__name__)

__all__ = ["STAGE", "ReconstructInputs", "read_inputs", "run"]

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
    table = read_keyframes(kf_dir / "keyframes.csv")
    if len(table) < cfg.min_keyframes:
        raise ProcessingError(
            f"only {len(table)} key frame(s) in {kf_dir / 'keyframes.csv'}; a reconstruction needs at least {cfg.min_keyframes}",
            hint="use a longer video or a higher keyframes.overlap",
        )
    names = [str(n) for n in table.image]
    enh = np.column_stack([table.e, table.n, table.h])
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

    @property
    def clock(self) -> ClockModel:
        """The key frames' clock model for :mod:`railsight.core.georef`."""
        return ClockModel(self.video, self.times, self.trajectories, self.right, self.forward, self.estimate_lever)


def _read_timing(project: Project, kfs: _KeyFrames) -> _Timing | None:
    """The key frames' clock model from ingest's frames.csv and ingest.json, or None when ingest's outputs lack it."""
    from railsight.core.georef import Trajectory, forward_vectors, right_vectors

    ing = project.stage_dir("ingest")
    try:
        meta = json.loads((ing / "ingest.json").read_text(encoding="utf-8"))
        frames = read_frames(ing / "frames.csv")
        kf_table = read_keyframes(project.stage_dir("keyframes") / "keyframes.csv")
    except (OSError, ValueError, InputError):
        return None
    videos = meta.get("videos") or []
    if not videos or not len(frames):
        return None
    starts = [int(v.get("first_frame", 0)) for v in videos]
    # A table without video numbers (an older ingest): each frame's video from where the videos start.
    vid = np.where(frames.video >= 0, frames.video, np.searchsorted(starts, frames.frame, side="right") - 1)
    t = frames.video_time_s
    if not np.isfinite(t).all():
        return None
    xyz = np.column_stack([frames.e, frames.n, frames.h]) - kfs.origin
    heading = frames.heading_deg
    ok = frames.gnss_ok & np.all(np.isfinite(xyz), axis=1)
    by_frame = {int(f): i for i, f in enumerate(frames.frame)}
    try:
        kf_index = [by_frame[int(f)] for f in kf_table.frame]
    except KeyError:
        return None
    if [str(n) for n in kf_table.image] != kfs.names:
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
    """Rotation about the track axis that turns the cameras' mean image-down axis to world down (:func:`~railsight.core.georef.level_about_track`)."""
    centres, downs = [], []
    for img in rec.images.values():
        if img.has_pose:
            m = np.asarray(img.cam_from_world().matrix(), dtype=np.float64)
            centres.append(np.asarray(img.projection_center(), dtype=np.float64))
            downs.append(m[1, :3])  # the camera's +y axis (image down) in world coordinates
    return level_about_track(centres, downs)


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


def _read_gcp_list(
    project: Project, settings: Settings, kfs: _KeyFrames, ctl: _Control | None
) -> list[tuple[str, str, NDArray[np.float64], NDArray[np.float64]]]:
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
            # IMREAD_GRAYSCALE gives uint8 (no copy here), which OpenCV's stubs do not say.
            for det in detect_aruco(np.asarray(gray, dtype=np.uint8), spec.dictionary, mask=mask):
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
    estimate_shift: bool = True, timing: _Timing | None = None, corr: GnssCorrections | None = None,
) -> dict[str, Any]:
    """Adjust each model with the GCPs as fixed control, GNSS centres as priors; write poses and points back.

    pycolmap 4.2.1 cannot add the GCP observations to images that already have
    points2D, so the adjustment runs in :func:`railsight.core.gcp_adjust.adjust_bundle`
    on arrays read from the model.  Only ``gcp`` points may be in ``control``.
    """
    return {str(m): _adjust_model(m, rec, control, obs, kfs, cfg, estimate_shift, timing, corr) for m, rec in enumerate(models)}


@dataclass
class _GnssPriors:
    """The GNSS camera-centre priors of one model's adjustment, and the corrections as its unknowns (None: none)."""

    centres: NDArray[np.float64]
    shift: NDArray[np.float64]
    sigma_m: float
    design: NDArray[np.float64] | None = None
    param_prior: NDArray[np.float64] | None = None
    param_sigma: NDArray[np.float64] | None = None
    param_start: NDArray[np.float64] | None = None


def _gnss_priors(
    rec: Any, image_ids: list[int], kfs: _KeyFrames, cfg: ReconstructSettings, estimate_shift: bool, timing: _Timing | None,
    corr: GnssCorrections | None,
) -> _GnssPriors:
    index = {n: i for i, n in enumerate(kfs.names)}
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
        gnss, design = corrected_positions(timing.clock, kf, corr.params)
        p_prior, p_sigma = -corr.params, corr.prior_sigma
        p_start = np.zeros_like(corr.params)  # from the fit, not from ingest's (possibly seconds off) clock
        sigma_m = corr.gnss_sigma_m  # fitted to the GCPs, not assumed
    known = np.all(np.isfinite(gnss), axis=1)
    # What the clock and lever arm leave of a common offset (a GNSS datum or antenna
    # phase-centre offset against the survey: seen 4 cm in height) goes as a shift.
    shift = np.median(centres[known] - gnss[known], axis=0) if estimate_shift and known.sum() >= 3 else np.zeros(3)
    return _GnssPriors(gnss + shift, shift, sigma_m, design, p_prior, p_sigma, p_start)


def _tie_observations(
    rec: Any, cam_of: dict[int, int], max_points: int
) -> tuple[list[int], NDArray[np.float64], list[int], list[int], list[Any]]:
    """The tie points of the adjustment (the longest tracks when capped) and their observations: camera, point, pixel."""
    pids = sorted(rec.point3D_ids())
    if max_points and len(pids) > max_points:
        # Longest tracks tie the most cameras together per unknown.
        lengths = np.asarray([rec.points3D[p].track.length() for p in pids])
        keep = np.sort(np.argsort(-lengths, kind="stable")[:max_points])
        pids = [pids[i] for i in keep]
    xyz = np.asarray([rec.points3D[p].xyz for p in pids], dtype=np.float64).reshape(-1, 3)
    oc, op, ouv = [], [], []
    for j, pid in enumerate(pids):
        for el in rec.points3D[pid].track.elements:
            oc.append(cam_of[el.image_id])
            op.append(j)
            ouv.append(rec.images[el.image_id].points2D[el.point2D_idx].xy)
    return pids, xyz, oc, op, ouv


def _adjust_model(
    m: int, rec: Any, control: dict[str, NDArray[np.float64]], obs: dict[str, list[_Obs]], kfs: _KeyFrames, cfg: ReconstructSettings,
    estimate_shift: bool, timing: _Timing | None, corr: GnssCorrections | None,
) -> dict[str, Any]:
    """Adjust model ``m`` (see :func:`_gcp_bundle_adjustment`); its report, with ``skipped`` when it was not adjusted."""
    import pycolmap

    from railsight.core.gcp_adjust import adjust_bundle

    t0 = time.time()
    image_ids = sorted(i for i in rec.reg_image_ids())
    cams = [rec.cameras[rec.images[i].camera_id] for i in image_ids]
    if any(c.model_name not in ("PINHOLE", "SIMPLE_PINHOLE") for c in cams):
        # The adjustment models no lens distortion: raw (distorted) frames are not adjusted.
        return {"skipped": "the camera model has distortion parameters; only undistorted key frames are adjusted"}
    cam_of = {iid: j for j, iid in enumerate(image_ids)}
    ks = np.asarray([c.calibration_matrix() for c in cams], dtype=np.float64)
    rots, trans = [], []
    for iid in image_ids:
        mat = np.asarray(rec.images[iid].cam_from_world().matrix(), dtype=np.float64)
        rots.append(mat[:, :3])
        trans.append(mat[:, 3])
    priors = _gnss_priors(rec, image_ids, kfs, cfg, estimate_shift, timing, corr)
    # Tie points with their observations (track length >= 2 by construction of the model).
    pids, xyz, oc, op, ouv = _tie_observations(rec, cam_of, cfg.adjust_max_points)
    gids = sorted(control)
    gc, gp, guv = [], [], []
    for g_index, gid in enumerate(gids):
        for o in obs.get(gid, []):
            if o.model == m and o.image_id in cam_of:
                gc.append(cam_of[o.image_id])
                gp.append(g_index)
                guv.append(o.uv)
    if not gc:
        return {"skipped": "no GCP observation in this model"}
    try:
        res = adjust_bundle(
            ks, np.asarray(rots), np.asarray(trans), xyz, oc, op, np.asarray(ouv).reshape(-1, 2),
            gnss_centres=priors.centres, gcp_xyz=np.asarray([control[g] for g in gids]).reshape(-1, 3),
            gcp_obs_camera=gc, gcp_obs_point=gp, gcp_obs_uv=np.asarray(guv).reshape(-1, 2),
            gnss_design=priors.design, param_prior=priors.param_prior, param_sigma=priors.param_sigma, param_start=priors.param_start,
            tie_sigma_px=cfg.tie_sigma_px, prior_sigma_m=priors.sigma_m, gcp_sigma_px=cfg.gcp_sigma_px,
            loss_scale=cfg.adjust_loss_scale, max_nfev=cfg.adjust_max_iterations,
        )
    except ValueError as exc:
        return {"skipped": str(exc)}
    if not (np.isfinite(res.tie_rms_px) and res.tie_rms_px <= max(3.0 * res.tie_rms_px_before, 2.0)):
        # A diverged solve (bad start, e.g. a wrong GCP similarity) must not replace the model.
        return {**res.to_dict(), "skipped": f"rejected: tie reprojection {res.tie_rms_px:.3g} px after vs {res.tie_rms_px_before:.3g} px before"}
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
    # A point the new poses leave degenerate (seen: one two-view point at 6.7e153 px, the
    # model's mean error with it) goes, by the mapper's own filter (pycolmap's default).
    max_err = float(pycolmap.IncrementalPipelineOptions().mapper.filter_max_reproj_error)
    bad = [pid for pid, p in rec.points3D.items() if not (math.isfinite(p.error) and p.error <= max_err)]
    for pid in bad:
        rec.delete_point3D(pid)
    report: dict[str, Any] = {
        **res.to_dict(), "control_points": len({gids[i] for i in gp}), "control_observations": len(gc),
        "tie_points": len(pids), "cameras": len(image_ids), "gnss_shift_m": [round(float(v), 4) for v in priors.shift],
        "gnss_sigma_m": summary_number(priors.sigma_m), "points_dropped": len(bad), "seconds": round(time.time() - t0, 3),
    }
    if priors.design is not None:
        report["corrections_delta"] = [float(v) for v in res.params]
    return report


def _corrections_account(corr: GnssCorrections, timing: _Timing) -> dict[str, Any]:
    """georef.json's account of the corrections: per video the final offset, its sigma, its source and the prior."""
    clocks = [
        {
            "clock_offset_s": timing.prior_s[v] + float(corr.params[v]),
            "clock_sigma_s": summary_number(float(corr.sigma[v])),
            "clock_source": "gcp_adjustment",
            "clock_correction_s": round(float(corr.params[v]), 5),
            "clock_prior_s": timing.prior_s[v],
            "clock_prior_sigma_s": timing.prior_sigma_s[v],
            "clock_prior_source": timing.prior_source[v],
        }
        for v in range(corr.n_videos)
    ]
    out: dict[str, Any] = {
        "clocks": clocks, "gnss_sigma_m": summary_number(corr.gnss_sigma_m), "gnss_rms_m": summary_number(corr.rms_m),
        "gnss_rms_uncorrected_m": summary_number(corr.prior_rms_m), "lever_arm_source": timing.lever_source,
        "lever_arm_applied_m": timing.lever_arm_m,
    }
    if timing.estimate_lever:
        k = corr.n_videos
        out["lever_arm_estimate_m"] = {
            "right": round(float(corr.params[k]), 4), "up": round(float(corr.params[k + 1]), 4),
            "forward": round(float(corr.params[k + 2]), 4),
            "right_sigma": summary_number(float(corr.sigma[k])), "up_sigma": summary_number(float(corr.sigma[k + 1])),
            "forward_sigma": summary_number(float(corr.sigma[k + 2])),
            "note": "added to the arm applied by ingest; the forward part separates from the clock only where the speed varies",
        }
    return out


def _fit_corrections(models: list[Any], kfs: _KeyFrames, timing: _Timing, params: CorrectionParams) -> GnssCorrections:
    """Fit the clock offsets, the lever arm (when unknown) and the GNSS sigma to the cameras as the GCPs placed them."""
    index = {n: i for i, n in enumerate(kfs.names)}
    idx, centres = [], []
    for rec in models:
        for name, c in _centres(rec).items():
            idx.append(index[name])
            centres.append(c)
    return fit_corrections(centres, idx, timing.clock, timing.prior_sigma_s, params)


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


def _check_agreement(corr: GnssCorrections, timing: _Timing, cfg: ReconstructSettings) -> None:
    """Stop when the GCP-tied cameras sit metres from their corrected GNSS positions: such a result must never look finished."""
    if corr.rms_m > cfg.gcp_gnss_max_rms_m:
        raise ProcessingError(
            f"the GCPs and the GNSS disagree by {corr.rms_m:.2f} m RMS even after fitting the clock offset "
            f"({corr.params[0]:+.3f} s to ingest's), {'the lever arm, ' if timing.estimate_lever else ''}and the GNSS weight to the GCPs",
            hint="check the survey's CRS and GCP ids, which GNSS log goes with the video, and inputs.lever_arm_m; set ingest.clock_offset_s "
            f"if the sync is far off (reconstruct.gcp_gnss_max_rms_m, now {cfg.gcp_gnss_max_rms_m:g} m, only for a GNSS known to be this poor)",
        )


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


def _clock_account(timing: _Timing | None, corr: GnssCorrections | None) -> dict[str, Any]:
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
    acc = _corrections_account(corr, timing)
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


@dataclass(frozen=True)
class _CoreParams:
    """The parameters of the core algorithms, built from ``settings.reconstruct`` in one place (:func:`_core_params`)."""

    gcp_tie: GcpTieParams
    corrections: CorrectionParams


def _core_params(cfg: ReconstructSettings) -> _CoreParams:
    return _CoreParams(
        gcp_tie=GcpTieParams(outlier_factor=cfg.gcp_outlier_factor, outlier_min_m=cfg.gcp_ransac_m),
        corrections=CorrectionParams(lever_arm_sigma_m=cfg.lever_arm_sigma_m, gnss_sigma_min_m=cfg.gnss_sigma_min_m),
    )


@dataclass
class _Mapped:
    """The models of the mapping step (largest first), the initial pair it started from, and how long it took."""

    models: list[Any]
    init: tuple[int, int, dict[str, Any]] | None
    matching_s: float
    mapping_s: float
    posed: dict[str, Any] | None = None  # the posed path's account (mounting, tracks), summary.json's ``posed``


@dataclass
class _Observed:
    """Control points (survey and ODM, local coordinates), their kinds and their observations in the models."""

    local: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    kind: dict[str, str] = field(default_factory=dict)
    obs: dict[str, list[_Obs]] = field(default_factory=dict)


@dataclass
class _GroundControl:
    """The ground-control step's outcome: georef.json's ``gcp`` report, the GNSS corrections, the residuals."""

    report: dict[str, Any] = field(
        default_factory=lambda: {"detected": {}, "similarity": None, "residuals": {}, "bundle_adjustment": None, "rejected": []}
    )
    corrections: GnssCorrections | None = None
    check_rows: list[CheckpointRow] = field(default_factory=list)
    gcp_rmse: float = math.nan
    timings: dict[str, float] = field(default_factory=dict)


def _require_control_for_unknowns(timing: _Timing | None, checked: ReconstructInputs) -> None:
    """An unknown lever arm or a provisional clock needs GCPs: say so before minutes of mapping."""
    no_control = checked.control is None and not checked.gcp_list
    if timing is not None and timing.estimate_lever and no_control:
        raise _lever_unknown("the project has no GCPs (inputs.gcps)")
    if timing is not None and timing.clock_pending and no_control:
        raise _clock_unknown("the project has no GCPs (inputs.gcps)")


def _features_matches_and_map(
    work: Path, kf_dir: Path, kfs: _KeyFrames, cfg: ReconstructSettings, progress: Progress, timing: _Timing | None = None
) -> _Mapped:
    """Steps 1-3: features, matches, the initial pair and incremental mapping (or the posed path's tracks and poses)."""
    if cfg.method == "posed":
        return _posed_map(kf_dir, kfs, cfg, progress, timing)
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
    return _Mapped(models, init, t_match, t_map)


def _keyframe_forward(kfs: _KeyFrames, timing: _Timing | None, chord_m: float = 12.0) -> NDArray[np.float64]:
    """``(N, 3)`` body forward axes: ingest's heading (the bogie chord) when known, else the GNSS path's chord, pitched by its grade."""
    xyz = kfs.local
    ok = np.all(np.isfinite(xyz), axis=1)
    idx = np.flatnonzero(ok)
    s = np.zeros(len(xyz))
    s[idx] = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz[idx, :2], axis=0), axis=1))])
    fwd = np.full((len(xyz), 3), np.nan)
    for i in idx:
        # The chord of the path centred on the key frame (shortened at the ends).
        a = idx[np.argmin(np.abs(s[idx] - (s[i] - chord_m / 2)))]
        b = idx[np.argmin(np.abs(s[idx] - (s[i] + chord_m / 2)))]
        if a == b:
            continue
        d = xyz[b] - xyz[a]
        horiz = float(np.linalg.norm(d[:2]))
        grade = d[2] / horiz if horiz > 0 else 0.0
        heading_known = timing is not None and bool(np.all(np.isfinite(timing.forward[i]))) and np.linalg.norm(timing.forward[i]) > 0
        h = timing.forward[i] if timing is not None and heading_known else d / max(horiz, 1e-9)
        fwd[i] = [h[0], h[1], grade]
    return fwd


def _posed_params(cfg: ReconstructSettings) -> tuple[Any, Any, Any]:
    from railsight.core.klt_tracks import KltParams
    from railsight.core.posed_mapping import MountParams, TriangulationParams

    if cfg.mount_min_baseline_m >= cfg.mount_max_baseline_m:
        raise ParameterError(
            f"reconstruct.mount_min_baseline_m ({cfg.mount_min_baseline_m:g}) must be below reconstruct.mount_max_baseline_m ({cfg.mount_max_baseline_m:g})",
            hint="fix them in railsight.yaml",
        )
    klt = KltParams(max_corners=cfg.klt_max_corners, window_px=cfg.klt_window_px, fb_max_px=cfg.klt_fb_max_px)
    mount = MountParams(min_baseline_m=cfg.mount_min_baseline_m, max_baseline_m=cfg.mount_max_baseline_m, seed=max(cfg.seed, 0))
    tri = TriangulationParams(max_reproj_px=cfg.posed_max_reproj_px, min_angle_deg=cfg.posed_min_angle_deg, min_views=cfg.posed_min_track_length,
        max_range_m=cfg.posed_max_range_m,
    )
    return klt, mount, tri


def _posed_images(kf_dir: Path, kfs: _KeyFrames, scale: float) -> Any:
    """The key frames as (grey, mask) at the KLT resolution, read one at a time (memory flat in the number of key frames)."""
    import cv2

    for name in kfs.names:
        gray = cv2.imread(str(kf_dir / name), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise InputError(f"{kf_dir / name}: not a readable image", hint="rerun 'railsight keyframes --force'")
        m = cv2.imread(str(kf_dir / "masks" / (Path(name).name + ".png")), cv2.IMREAD_GRAYSCALE)
        mask = m if m is not None and m.shape == gray.shape else None
        if scale != 1.0:
            size = (int(round(gray.shape[1] * scale)), int(round(gray.shape[0] * scale)))
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
            mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST) if mask is not None else None
        yield np.asarray(gray, dtype=np.uint8), (None if mask is None else np.asarray(mask, dtype=np.uint8))


def _point_colours(kf_dir: Path, names: list[str], image: NDArray[np.int64], uv: NDArray[np.float64]) -> NDArray[np.uint8]:
    """RGB of each point where it was first seen (OpenCV pixels), each image decoded once at half size (sparse.ply's colours only)."""
    import cv2

    rgb = np.zeros((len(image), 3), np.uint8)
    for i in np.unique(image):
        sel = np.flatnonzero(image == i)
        bgr = cv2.imread(str(kf_dir / names[int(i)]), cv2.IMREAD_REDUCED_COLOR_2)
        if bgr is None:
            continue
        xy = np.clip(np.round((uv[sel] + 0.5) / 2 - 0.5).astype(int), 0, [bgr.shape[1] - 1, bgr.shape[0] - 1])
        rgb[sel] = bgr[xy[:, 1], xy[:, 0]][:, ::-1]
    return rgb


def _posed_map(kf_dir: Path, kfs: _KeyFrames, cfg: ReconstructSettings, progress: Progress, timing: _Timing | None) -> _Mapped:
    """Steps 1-3 of ``reconstruct.method: posed``: KLT tracks, poses from GNSS + heading + the estimated mounting, triangulation, BA.

    See :mod:`railsight.core.klt_tracks` and :mod:`railsight.core.posed_mapping`.
    """
    from railsight.core.klt_tracks import track_sequence
    from railsight.core.posed_mapping import base_rotations, estimate_mounting, triangulate_tracks

    if not kfs.undistorted:
        raise ProcessingError(
            "reconstruct.method posed needs undistorted key frames (a pinhole camera); these are raw frames",
            hint="calibrate the camera and rerun 'railsight keyframes --force', or set reconstruct.method: incremental",
        )
    klt_p, mount_p, tri_p = _posed_params(cfg)
    cam = kfs.camera
    k = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]])
    width, height = int(cam["width"]), int(cam["height"])
    scale = min(1.0, cfg.klt_max_image_size / max(width, height))
    progress.start(None, "KLT tracks")
    t0 = time.time()
    tracks = track_sequence(_posed_images(kf_dir, kfs, scale), klt_p)
    # Back to full-resolution OpenCV pixels.
    tracks.uv = (tracks.uv + 0.5) / scale - 0.5
    uv_cv = tracks.uv
    t_tracks = time.time() - t0
    progress.start(None, "poses and triangulation")
    t0 = time.time()
    fwd = _keyframe_forward(kfs, timing)
    known = np.all(np.isfinite(kfs.local), axis=1) & np.all(np.isfinite(fwd), axis=1)
    base = np.full((len(kfs.names), 3, 3), np.nan)
    base[known] = base_rotations(fwd[known])
    # The mounting from pairs a few metres apart, where both are known.
    pairs = []
    idx = np.flatnonzero(known)
    target = (cfg.mount_min_baseline_m + cfg.mount_max_baseline_m) / 2
    for a in idx:
        d = np.linalg.norm(kfs.local[idx] - kfs.local[a], axis=1)
        after = idx > a
        if not after.any():
            break
        b = idx[after][np.argmin(np.abs(d[after] - target))]
        uv_a, uv_b, _ = tracks.common(int(a), int(b))
        pairs.append((uv_a, uv_b, base[a], kfs.local[b] - kfs.local[a]))
    mount = estimate_mounting(pairs, k, mount_p)
    if mount is None:
        raise ProcessingError(
            f"the camera mounting could not be estimated: no pair of key frames {cfg.mount_min_baseline_m:g}-{cfg.mount_max_baseline_m:g} m apart "
            "shares enough KLT tracks on a ground plane",
            hint="check the key-frame masks and reconstruct.mount_*_baseline_m, or set reconstruct.method: incremental",
        )
    rot = np.full_like(base, np.nan)
    rot[known] = mount.rotation[None] @ base[known]
    cam_idx = tracks.image
    use = known[cam_idx]
    # COLMAP's pixel convention (centres at +0.5) for the model and its camera.
    uv = uv_cv + COLMAP_PIXEL_OFFSET
    tri = triangulate_tracks(cam_idx[use], tracks.track[use], uv[use], k, np.nan_to_num(rot), np.nan_to_num(kfs.local), tri_p)
    obs_keep = np.zeros(len(cam_idx), bool)
    obs_keep[np.flatnonzero(use)[tri.obs]] = True
    rec = _posed_model(kf_dir, kfs, k, width, height, rot, known, cam_idx, tracks.track, uv, obs_keep, tri, uv_cv)
    ba = _posed_bundle_adjustment(rec, kfs, cfg)
    t_map = time.time() - t0
    pitch, yaw, roll = mount.angles_deg()
    account = {
        "tracks": int(tracks.n_tracks), "observations": int(len(tracks.track)), "points": int(rec.num_points3D()),
        "klt_scale": round(scale, 4), "tracks_s": round(t_tracks, 3),
        "mounting": {"pitch_deg": round(pitch, 4), "yaw_deg": round(yaw, 4), "roll_deg": round(roll, 4), "pairs": mount.pairs,
                     "spread_deg": round(mount.spread_deg, 4), "rotation": np.round(mount.rotation, 8).tolist()},
        "bundle_adjustment": ba,
    }
    if rec.num_reg_images() < 2:
        raise ProcessingError(
            f"no model could be built from the {len(kfs.names)} key frames (too few KLT tracks between them)",
            hint="check the key-frame overlap (keyframes.overlap) and the masks, or set reconstruct.method: incremental",
        )
    return _Mapped([rec], None, t_tracks, t_map, account)


def _posed_model(
    kf_dir: Path, kfs: _KeyFrames, k: NDArray[np.float64], width: int, height: int, rot: NDArray[np.float64], known: NDArray[np.bool_],
    cam_idx: NDArray[np.int64], track: NDArray[np.int64], uv: NDArray[np.float64], obs_keep: NDArray[np.bool_], tri: Any,
    uv_cv: NDArray[np.float64],
) -> Any:
    """A pycolmap Reconstruction of the known poses and the triangulated tracks (one shared PINHOLE camera, one rig)."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=width, height=height, params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], camera_id=1)
    rec.add_camera(camera)
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(camera.sensor_id)
    rec.add_rig(rig)
    point_of_track = {int(t): j for j, t in enumerate(tri.track)}
    # Per point: its (image id, point2D index) elements, and the observation where it was first seen.
    elements: dict[int, list[tuple[int, int]]] = {}
    first_obs: dict[int, int] = {}
    for i in np.flatnonzero(known):
        image_id = int(i) + 1
        sel = np.flatnonzero((cam_idx == i) & obs_keep)
        frame = pycolmap.Frame(frame_id=image_id, rig_id=1)
        frame.add_data_id(pycolmap.data_t(camera.sensor_id, image_id))
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rot[i]), -rot[i] @ kfs.local[i])
        rec.add_frame(frame)
        pts = pycolmap.Point2DList([pycolmap.Point2D(uv[m]) for m in sel])
        rec.add_image(pycolmap.Image(name=kfs.names[i], points2D=pts, camera_id=1, image_id=image_id, frame_id=image_id))
        for p2d, m in enumerate(sel):
            j = point_of_track[int(track[m])]
            elements.setdefault(j, []).append((image_id, p2d))
            first_obs.setdefault(j, int(m))
    kept = [j for j in range(len(tri.xyz)) if len(elements.get(j, [])) >= 2]
    firsts = np.asarray([first_obs[j] for j in kept], dtype=np.int64)
    rgb = _point_colours(kf_dir, kfs.names, cam_idx[firsts], uv_cv[firsts]) if kept else np.zeros((0, 3), np.uint8)
    for j, colour in zip(kept, rgb):
        tr = pycolmap.Track()
        for image_id, p2d in elements[j]:
            tr.add_element(image_id, p2d)
        rec.add_point3D(tri.xyz[j], tr, colour)
    return rec


def _posed_bundle_adjustment(rec: Any, kfs: _KeyFrames, cfg: ReconstructSettings) -> dict[str, Any]:
    """Bundle adjustment of the posed model with the GNSS centres as position priors (pycolmap); intrinsics fixed unless refined."""
    import pycolmap

    t0 = time.time()
    rec.update_point_3d_errors()
    before = rec.compute_mean_reprojection_error()
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = cfg.refine_intrinsics
    opts.refine_principal_point = False
    opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.solver_options.num_threads = cfg.num_threads
    opts.ceres.solver_options.max_num_iterations = cfg.posed_ba_iterations
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    if not cfg.refine_intrinsics:
        for cam_id in rec.cameras:
            config.set_constant_cam_intrinsics(cam_id)
    cov = np.diag([cfg.prior_sigma_m**2] * 3)
    priors = []
    for image_id in rec.reg_image_ids():
        img = rec.images[image_id]
        p = kfs.local[image_id - 1]
        priors.append(pycolmap.PosePrior(corr_data_id=img.data_id, position=p, position_covariance=cov,
                                         coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
    prior_opts = pycolmap.PosePriorBundleAdjustmentOptions()
    pycolmap.create_pose_prior_bundle_adjuster(opts, prior_opts, config, priors, rec).solve()
    rec.update_point_3d_errors()
    after = rec.compute_mean_reprojection_error()
    res = _gnss_residuals([rec], kfs)
    return {"reprojection_px_before": summary_number(before), "reprojection_px": summary_number(after),
            "gnss_rms_m": summary_number(rms_3d(res) if len(res) else math.nan), "seconds": round(time.time() - t0, 3)}


def _align_models_to_gnss(
    models: list[Any], kfs: _KeyFrames, cfg: ReconstructSettings, warnings: list[str], posed: bool = False
) -> list[dict[str, Any]]:
    """Step 4: each model onto its GNSS positions, levelled about the track; georef.json's ``gnss_alignment``.

    A posed model is built in the GNSS frame: it is not moved (levelling it
    would assume a camera without roll), only its fit is measured.
    """
    gnss_fits = []
    for rec in models:
        t: Similarity | None
        if posed:
            res = _gnss_residuals([rec], kfs)
            t, rms = Similarity(), rms_3d(res) if len(res) else math.nan
        else:
            t, rms = _align_to_gnss(rec, kfs, cfg)
        gnss_fits.append({"transform": t.to_dict() if t else None, "rmse_m": summary_number(rms), "registered": rec.num_reg_images()})
        if not (rms <= max(10 * cfg.prior_sigma_m, 0.5)):
            warnings.append(
                f"a model of {rec.num_reg_images()} key frames departs from its GNSS positions by {rms:.2f} m RMS: "
                "its geometry is probably wrong (check the key-frame overlap and reconstruct.init_* settings)"
            )
    return gnss_fits


def _registration(models: list[Any], kfs: _KeyFrames, warnings: list[str]) -> tuple[list[str], list[str]]:
    """The registered and the unregistered key frames, warning of partial models and of frames left out."""
    registered = sorted({img.name for rec in models for img in rec.images.values() if img.has_pose})
    unregistered = [n for n in kfs.names if n not in set(registered)]
    if len(models) > 1:
        warnings.append(
            f"{len(models)} partial models (sizes {', '.join(str(r.num_reg_images()) for r in models)}); "
            "each is tied to the GNSS track in the same local frame and written as sparse/<i>"
        )
    if unregistered:
        warnings.append(f"{len(unregistered)} of {len(kfs.names)} key frames not registered: " + ", ".join(unregistered[:10]))
    return registered, unregistered


def _observe_control(
    models: list[Any], kf_dir: Path, checked: ReconstructInputs, settings: Settings, progress: Progress, report: dict[str, Any]
) -> _Observed:
    """Step 5a: ArUco targets detected in the registered key frames and ODM observations, per control point."""
    seen = _Observed()
    if checked.control is not None:
        seen.local.update(checked.control.local)
        seen.kind.update(checked.control.kind)
    name_to_obs = {img.name: (m, img.image_id) for m, rec in enumerate(models) for img in rec.images.values() if img.has_pose}
    for gid, o in _detect_targets(kf_dir, models, settings, progress):
        if gid in seen.local:
            seen.obs.setdefault(gid, []).append(o)
    for gid, image, uv, local in checked.gcp_list:
        if image not in name_to_obs:
            continue
        seen.local.setdefault(gid, local)
        seen.kind.setdefault(gid, "gcp")
        m, iid = name_to_obs[image]
        seen.obs.setdefault(gid, []).append(_Obs(m, iid, image, uv, "gcp_list"))
    report["detected"] = {gid: len(v) for gid, v in sorted(seen.obs.items())}
    return seen


def _tie_models_to_gcps(
    models: list[Any], kfs: _KeyFrames, seen: _Observed, has_survey: bool, cfg: ReconstructSettings, params: GcpTieParams,
    report: dict[str, Any], warnings: list[str],
) -> list[str]:
    """Step 5b: the similarity of the models onto the triangulated GCPs (leave-one-out outliers out); the GCPs used."""
    src, dst, used = [], [], []
    for gid in (g for g in seen.local if seen.kind.get(g) == "gcp"):
        xyz, _rms_px, _n = _triangulate(models, seen.obs.get(gid, []), cfg.gcp_max_reproj_px)
        if xyz is not None:
            src.append(xyz)
            dst.append(seen.local[gid])
            used.append(gid)
    inlier_ids: list[str] = list(used)
    if len(used) >= 3:
        tie = tie_to_gcps(src, dst, params)
        loo = tie.outliers
        outliers = [used[i] for i, _ in loo.rejected]
        for i, r_m in loo.rejected:
            warnings.append(
                f"GCP {used[i]} disagrees with the other GCPs by {r_m:.3f} m (leave-one-out; they agree to {loo.scale:.3f} m) "
                "and was left out: check its survey coordinates and its target id"
            )
        if tie.transform is None:
            warnings.append("the triangulated GCPs are collinear; the model keeps its GNSS georeferencing")
        else:
            sim = _to_sim3d(tie.transform)
            for rec in models:
                rec.transform(sim)
            kfs.tied = _tied_track(models, kfs)
            inlier_ids = [g for g, ok in zip(used, loo.inliers) if ok]
            report["similarity"] = {
                **tie.transform.to_dict(), "inliers": inlier_ids, "outliers": outliers,
                "leave_one_out_m": {g: summary_number(r) for g, r in zip(used, loo.loo_residuals)},
            }
        report["rejected"] = [{"id": used[i], "leave_one_out_m": round(r_m, 4), "others_agree_m": summary_number(loo.scale)} for i, r_m in loo.rejected]
    elif has_survey:
        warnings.append(f"only {len(used)} GCP(s) seen in two or more registered key frames: no GCP similarity, the GNSS georeferencing stays")
    return inlier_ids


def _fit_clock_to_gcps(
    models: list[Any], kfs: _KeyFrames, timing: _Timing | None, inside_gcps: int, cfg: ReconstructSettings, params: _CoreParams,
    report: dict[str, Any],
) -> GnssCorrections | None:
    """Step 5c: the clock, the lever arm and the GNSS weight fitted to the GCP-tied cameras, when the GCPs allow it."""
    # The clock, the lever arm and the GNSS weight are fitted to the GCPs when the GCPs
    # define the datum where the train drove (on the demo, 2 such GCPs and one far
    # ahead gave a 7 cm wrong shift).
    fit_ok = (
        timing is not None and cfg.gnss_shift_min_gcps > 0 and report["similarity"] is not None
        and inside_gcps >= cfg.gnss_shift_min_gcps
    )
    if timing is not None and timing.estimate_lever and not (fit_ok and inside_gcps >= 3):
        raise _lever_unknown(f"only {inside_gcps} GCP(s) along the driven track tie the model")
    if timing is not None and timing.clock_pending and not fit_ok:
        raise _clock_unknown(f"only {inside_gcps} GCP(s) along the driven track tie the model")
    if not fit_ok or timing is None:
        return None
    corr = _fit_corrections(models, kfs, timing, params.corrections)
    report["gnss_prefit"] = _corrections_account(corr, timing)
    _check_agreement(corr, timing, cfg)  # no adjustment mends metres
    return corr


def _adjust_with_gcps(
    models: list[Any], kfs: _KeyFrames, seen: _Observed, inlier_ids: list[str], inside_gcps: int, timing: _Timing | None,
    cfg: ReconstructSettings, params: _CoreParams, control: _GroundControl, progress: Progress, warnings: list[str],
) -> None:
    """Step 5d: the bundle adjustment with the GCPs fixed; the corrections it refines replace ``control.corrections``."""
    report, corr = control.report, control.corrections
    progress.start(None, "bundle adjustment with GCPs")
    t_ba = time.time()
    shift_ok = cfg.gnss_shift_min_gcps > 0 and report["similarity"] is not None and inside_gcps >= cfg.gnss_shift_min_gcps
    report["gnss_shift_estimated"] = shift_ok
    report["bundle_adjustment"] = _gcp_bundle_adjustment(
        models, {g: seen.local[g] for g in inlier_ids}, seen.obs, kfs, cfg, estimate_shift=shift_ok,
        timing=timing, corr=corr,
    )
    if corr is not None and timing is not None:
        # The adjustment refined the corrections (of the largest model, which is listed first).
        delta = next((r.get("corrections_delta") for r in report["bundle_adjustment"].values() if "corrections_delta" in r), None)
        if delta is not None:
            adjusted = corr.params + np.asarray(delta)
            # The sigmas: the same fit on the adjusted cameras (which the priors pulled
            # towards the GNSS, so its GNSS sigma would read low: the fitted one stays).
            final = _fit_corrections(models, kfs, timing, params.corrections)
            report["corrections_refit"] = [round(float(v), 5) for v in final.params]
            control.corrections = GnssCorrections(
                adjusted, final.sigma, corr.prior_sigma, corr.gnss_sigma_m, final.rms_m, corr.prior_rms_m, corr.n_videos
            )
    control.timings["gcp_adjustment_s"] = round(time.time() - t_ba, 3)
    for m, rep in report["bundle_adjustment"].items():
        if "skipped" in rep:
            warnings.append(f"GCP bundle adjustment of model {m} skipped: {rep['skipped']}")


def _control_residuals(models: list[Any], kfs: _KeyFrames, seen: _Observed, inlier_ids: list[str], cfg: ReconstructSettings, control: _GroundControl) -> None:
    """Step 6: GCPs and check points re-triangulated in the final model and compared to the survey.

    As for check points, the GCP RMSE is over those the train drove past: one
    ahead of the last key frame is triangulated from a few distant, nearly
    collinear views.
    """
    res = []
    for gid in inlier_ids:
        xyz, rms_px, n = _triangulate(models, seen.obs.get(gid, []), cfg.gcp_max_reproj_px)
        if xyz is not None:
            d = xyz - seen.local[gid]
            inside = kfs.drove_past(seen.local[gid])
            if inside:
                res.append(d)
            control.report["residuals"][gid] = {"dE": d[0], "dN": d[1], "dh": d[2], "views": n, "rms_px": summary_number(rms_px), "inside": inside}
    control.gcp_rmse = rms_3d(np.asarray(res)) if res else math.nan
    for gid in sorted(g for g in seen.local if seen.kind.get(g) == "check"):
        xyz, rms_px, n = _triangulate(models, seen.obs.get(gid, []), cfg.gcp_max_reproj_px)
        if xyz is not None:
            d = xyz - seen.local[gid]
            inside = kfs.drove_past(seen.local[gid])
            control.check_rows.append(CheckpointRow(gid, float(d[0]), float(d[1]), float(d[2]), inside))


def _ground_control(
    models: list[Any], kfs: _KeyFrames, kf_dir: Path, checked: ReconstructInputs, timing: _Timing | None, settings: Settings,
    params: _CoreParams, progress: Progress, warnings: list[str],
) -> _GroundControl:
    """Step 5-6: tie the models to the GCPs, fit the GNSS corrections, adjust, and measure GCPs and check points."""
    cfg = settings.reconstruct
    control = _GroundControl()
    if checked.control is None and not checked.gcp_list:
        return control
    t0 = time.time()
    seen = _observe_control(models, kf_dir, checked, settings, progress, control.report)
    inlier_ids = _tie_models_to_gcps(models, kfs, seen, checked.control is not None, cfg, params.gcp_tie, control.report, warnings)
    inside_gcps = sum(kfs.drove_past(seen.local[g]) for g in inlier_ids)
    control.corrections = _fit_clock_to_gcps(models, kfs, timing, inside_gcps, cfg, params, control.report)
    # One GCP already helps: the GNSS priors in the adjustment fix the datum, the GCPs correct it locally.
    # Check points never enter: inlier_ids holds only kind "gcp".
    if cfg.gcp_bundle_adjustment and inlier_ids:
        _adjust_with_gcps(models, kfs, seen, inlier_ids, inside_gcps, timing, cfg, params, control, progress, warnings)
    _control_residuals(models, kfs, seen, inlier_ids, cfg, control)
    control.report["seconds"] = round(time.time() - t0, 3)
    if control.corrections is not None and timing is not None:
        _check_agreement(control.corrections, timing, cfg)
    _check_gcp_fit(control.gcp_rmse, inside_gcps, control.corrections is not None, timing, cfg)
    return control


def _check_gcp_fit(gcp_rmse_m: float, inside_gcps: int, clock_fitted: bool, timing: _Timing | None, cfg: ReconstructSettings) -> None:
    """Stop when the final model misses its own GCPs by decimetres: such a result must never look finished.

    The GCPs are fixed in the adjustment, so a well-tied model meets them to a
    few centimetres (0.01-0.06 m on the simulated campaigns); what pulls it away
    is a GNSS that disagrees with them, most often a clock the GCPs were too few
    to fit (a 60 m curve at 30 km/h, 2 GCPs, a heading-rate sync 0.17 s off:
    GCPs 0.68 m, check points 1.48 m).
    """
    if not gcp_rmse_m > cfg.gcp_max_rmse_m:  # NaN (no GCP re-triangulated) passes: nothing to judge
        return
    if timing is not None and not clock_fitted:
        v = int(np.argmax(timing.prior_sigma_s))
        why = (
            f"the clock offset ({timing.prior_source[v]}, +/-{timing.prior_sigma_s[v]:.2f} s) was not fitted to them "
            f"({inside_gcps} GCP(s) along the driven track; reconstruct.gnss_shift_min_gcps={cfg.gnss_shift_min_gcps} needed)"
        )
    else:
        why = "the GNSS positions disagree with them"
    raise ProcessingError(
        f"the final model misses its own GCPs by {gcp_rmse_m:.2f} m RMS (reconstruct.gcp_max_rmse_m {cfg.gcp_max_rmse_m:g} m): {why}",
        hint="set ingest.clock_offset_s and ingest.clock_offset_sigma_s from a known sync, survey more GCPs along the track, "
        "or check the survey's CRS and GCP ids",
    )


def _write_models(tmp: Path, models: list[Any], kfs: _KeyFrames, crs: str) -> None:
    """``sparse/<i>`` (COLMAP binary, local coordinates) and ``sparse.ply`` (all points, absolute coordinates)."""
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
              comments=[f"crs {crs}", "coordinates absolute (origin already added)"])


def _gnss_residuals(models: list[Any], kfs: _KeyFrames) -> NDArray[np.float64]:
    """The registered camera centres minus their (uncorrected) GNSS positions."""
    gnss_res = []
    index = {n: i for i, n in enumerate(kfs.names)}
    for rec in models:
        for name, c in _centres(rec).items():
            p = kfs.local[index[name]]
            if np.all(np.isfinite(p)):
                gnss_res.append(c - p)
    return np.asarray(gnss_res)


def _georef(settings: Settings, kfs: _KeyFrames, gnss_fits: list[dict[str, Any]], control: _GroundControl, timing: _Timing | None) -> Georef:
    report = control.report
    return Georef(
        crs=settings.project.crs,
        origin=kfs.origin.tolist(),
        adjustment={
            "gnss_alignment": gnss_fits,
            "gcp": report,
            "transform": report["similarity"] or (gnss_fits[0]["transform"] if gnss_fits else None),
            "residuals": report["residuals"],
        },
        georeferenced_by=_georeferenced_by(report),
        clock=_clock_account(timing, control.corrections),
    )


def _summary(
    models: list[Any], kfs: _KeyFrames, registered: list[str], georef: Georef, control: _GroundControl, mapped: _Mapped, seconds: float
) -> ReconstructionSummary:
    """summary.json's figures (DESIGN.md's keys first)."""
    reproj = [rec.compute_mean_reprojection_error() for rec in models]
    weights = [rec.compute_num_observations() for rec in models]
    reprojection_px = float(np.average(reproj, weights=weights)) if sum(weights) else math.nan
    gnss_res = _gnss_residuals(models, kfs)
    # The accuracy of the mapped corridor: check points the train drove past.
    # Those ahead of the last key frame (seen only from afar) are listed apart.
    inside_rows = [(r.dE, r.dN, r.dh) for r in control.check_rows if r.inside]
    outside_rows = [(r.dE, r.dN, r.dh) for r in control.check_rows if not r.inside]
    check_rmse = rms_3d(np.asarray(inside_rows)) if inside_rows else math.nan
    check_rmse_outside = rms_3d(np.asarray(outside_rows)) if outside_rows else math.nan
    corr, report, account = control.corrections, control.report, georef.to_dict()
    return ReconstructionSummary({
        "registered": len(registered),
        "total": len(kfs.names),
        "registered_fraction": round(len(registered) / len(kfs.names), 4),
        "models": [r.num_reg_images() for r in models],
        "points": int(sum(r.num_points3D() for r in models)),
        "reprojection_px": summary_number(reprojection_px),
        "gcp_rmse_m": summary_number(control.gcp_rmse),
        "gcps_used": len(report["residuals"]),
        "checkpoint_rmse_m": summary_number(check_rmse),
        "checkpoints": len(inside_rows),
        "checkpoint_rmse_beyond_track_m": summary_number(check_rmse_outside),
        "checkpoints_beyond_track": len(outside_rows),
        # Against the GNSS positions as corrected (clock, lever arm) when they were fitted to the GCPs.
        "gnss_rmse_m": summary_number(corr.rms_m if corr is not None else rms_3d(gnss_res)),
        "gnss_rmse_uncorrected_m": summary_number(rms_3d(gnss_res)),
        "georeferenced_by": georef.georeferenced_by,
        **{k: account[k] for k in _CLOCK_KEYS if k in account},
        "gcps_rejected": report["rejected"],
        "seconds": round(seconds, 3),
        "seconds_per_keyframe": round(seconds / len(kfs.names), 4),
        "initial_pair": mapped.init[2] if mapped.init else None,
        "timings": {"features_matching_s": round(mapped.matching_s, 3), "mapping_s": round(mapped.mapping_s, 3), **control.timings},
        "method": "posed" if mapped.posed is not None else "incremental",
        **({"posed": mapped.posed} if mapped.posed is not None else {}),
    })


def run(project: Project, settings: Settings, progress: Progress) -> StageResult:
    """Reconstruct and georeference the key frames; see the module docstring.

    In a project mapped in chunks the pipeline gathers the chunks' models
    instead (:mod:`railsight.stages.merge.reconstruct`).
    """
    import pycolmap

    started = time.time()
    cfg = settings.reconstruct
    params = _core_params(cfg)
    kf_dir = project.stage_dir("keyframes")
    checked = read_inputs(project, settings)
    kfs = checked.keyframes
    warnings = list(checked.warnings)
    timing = _read_timing(project, kfs)
    _require_control_for_unknowns(timing, checked)
    if cfg.seed >= 0:
        pycolmap.set_random_seed(cfg.seed)
    # COLMAP logs every image and pair through glog (thousands of lines on stderr):
    # only its warnings, unless railsight itself is asked for debug output.
    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.DEBUG) else 1
    out_dir = project.stage_dir("reconstruction")
    with atomic_dir(out_dir) as tmp:
        work = tmp / "work"
        work.mkdir()
        mapped = _features_matches_and_map(work, kf_dir, kfs, cfg, progress, timing)
        models = mapped.models
        gnss_fits = _align_models_to_gnss(models, kfs, cfg, warnings, posed=mapped.posed is not None)
        registered, unregistered = _registration(models, kfs, warnings)
        control = _ground_control(models, kfs, kf_dir, checked, timing, settings, params, progress, warnings)
        _write_models(tmp, models, kfs, settings.project.crs)
        georef = _georef(settings, kfs, gnss_fits, control, timing)
        write_georef(tmp, georef)
        write_checkpoints(tmp, control.check_rows)
        (tmp / "unregistered.txt").write_text("".join(f"{n}\n" for n in unregistered), encoding="utf-8")
        summary = _summary(models, kfs, registered, georef, control, mapped, time.time() - started)
        write_summary(tmp, summary)
        shutil.rmtree(work, ignore_errors=True)
    return StageResult(outputs=[out_dir], warnings=warnings, summary=summary.figures)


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
