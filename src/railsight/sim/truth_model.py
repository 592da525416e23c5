"""A reconstruction made from the simulator's truth, written as the reconstruct stage writes one.

Tests and benchmarks of the stages after ``reconstruct`` use it to score those
stages in isolation (and cheaply): the key frames' truth poses, and truth 3-D
points scattered over the world's surface (ballast, slopes, sleeper tops and
rail heads, at a density like SfM's), go into ``reconstruction/sparse/0`` (a
COLMAP binary model in local coordinates = project CRS minus
``georef.json``'s ``origin``), with ``georef.json``, ``summary.json``
(``checkpoint_rmse_m`` 0: the poses are exact) and ``sparse.ply``; the
manifest then records ``reconstruct`` as done.  It is not a stand-in for the
stage under test, only for its input.

The model's camera follows COLMAP's pixel convention (first pixel centre at
0.5, 0.5), as a pycolmap reconstruction of the key frames does: its
principal point is the key frames' OpenCV one plus 0.5.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from railsight.io.atomic import atomic_dir
from railsight.io.colmap_model import COLMAP_PIXEL_OFFSET, write_ply
from railsight.io.products.keyframes import read_keyframes
from railsight.io.products.reconstruction import (
    Georef,
    ReconstructionSummary,
    write_georef,
    write_summary,
)
from railsight.project import Project, StageRecord, fingerprint_paths
from railsight.sim.campaign import world_spec_for
from railsight.sim.presets import CampaignSpec
from railsight.sim.world import World

__all__ = ["surface_height", "write_truth_reconstruction"]


def surface_height(world: World, s: NDArray, d: NDArray) -> NDArray[np.float64]:
    """Height above top of rail of the rendered surface seen from above at track coordinates ``(s, d)``.

    The ground profile, raised to the sleeper tops over the sleepers, to the
    rail tops over the rail heads (gauge defects, cant, geometry faults and
    track shifts included) and to the target plates; masts are left out.
    """
    sp = world.spec
    s = np.asarray(s, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    z = world.ground_z(d)
    k = np.rint(s / sp.sleeper_pitch_m)
    on_sleeper = np.abs(s - k * sp.sleeper_pitch_m) <= 0.5 * sp.sleeper_width_m
    for c in world.track_offsets:
        z = np.where(on_sleeper & (np.abs(d - c) <= 0.5 * sp.sleeper_length_m), world.sleeper_top_z, z)
    for track in range(len(world.track_offsets)):
        for side in ("left", "right"):
            centre = world.rail_offset(track, side, s)
            top = world.rail_top_dz(track, side, s) if world.has_heights else 0.0
            z = np.where(np.abs(d - centre) <= 0.5 * sp.rail_head_width_m, top, z)
    # Target plates lie flat 5 mm above the highest ground under them (their small yaw jitter ignored).
    half = 0.5 * world.target_plate_size()
    for t in world.targets:
        plate = (np.abs(s - t.s) <= half) & (np.abs(d - t.d) <= half)
        if plate.any():
            top = float(np.max(world.ground_z(np.array([t.d - half, t.d, t.d + half])))) + 0.005
            z = np.where(plate, top, z)
    return z


def _quat_to_r(q: NDArray) -> NDArray[np.float64]:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def write_truth_reconstruction(
    campaign: Path, project: Project, points_per_m2: float = 40.0, half_width_m: float = 6.0, ahead_m: float = 25.0, seed: int = 0
) -> Path:
    """Write ``reconstruction/`` from the campaign's truth for the project's key frames; returns the folder.

    Parameters
    ----------
    campaign
        The simulated campaign (its ``truth/``).
    project
        A project whose ``keyframes`` stage has run.
    points_per_m2
        Density of the truth surface points.
    half_width_m
        Points are scattered over this half-width around the track.
    ahead_m
        ... and from the first key frame to this far beyond the last one.
    seed
        Seed of the point scatter.
    """
    import pycolmap

    kf_dir = project.stage_dir("keyframes")
    keys = read_keyframes(kf_dir / "keyframes.csv")
    cam = json.loads((kf_dir / "keyframes.json").read_text(encoding="utf-8"))["camera"]
    with (campaign / "truth" / "poses.csv").open(newline="", encoding="utf-8") as fh:
        poses = {int(r["frame"]): r for r in csv.DictReader(fh)}
    info = json.loads((campaign / "truth" / "world.json").read_text(encoding="utf-8"))
    world = World(world_spec_for(CampaignSpec(**info["spec"])))
    frames = keys.frame.tolist()
    centres = np.array([[float(poses[f][k]) for k in "enh"] for f in frames])
    origin = np.round(np.median(centres, axis=0))
    chain = np.array([float(poses[f]["chainage_m"]) for f in frames])

    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(
        model="PINHOLE", width=int(cam["width"]), height=int(cam["height"]), camera_id=1,
        params=[cam["fx"], cam["fy"], cam["cx"] + COLMAP_PIXEL_OFFSET, cam["cy"] + COLMAP_PIXEL_OFFSET],
    )
    rec.add_camera_with_trivial_rig(camera)
    for i, (name, f) in enumerate(zip(keys.image.tolist(), frames, strict=True), start=1):
        p = poses[f]
        r = _quat_to_r(np.array([float(p[k]) for k in ("qw", "qx", "qy", "qz")]))
        c = np.array([float(p[k]) for k in "enh"]) - origin
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(r), -r @ c)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i), pose)

    rng = np.random.default_rng(seed)
    s_lo, s_hi = float(chain.min()), float(chain.max()) + ahead_m
    n = int(points_per_m2 * (s_hi - s_lo) * 2 * half_width_m)
    s = rng.uniform(s_lo, s_hi, n)
    d = rng.uniform(-half_width_m, half_width_m, n)
    xyz = world.alignment.offset_points(s, d, surface_height(world, s, d))
    local = xyz - origin
    grey = np.full(3, 128, np.uint8)
    for p in local:
        rec.add_point3D(p, pycolmap.Track(), grey)

    out = project.stage_dir("reconstruction")
    crs = str(info["crs"])
    with atomic_dir(out) as tmp:
        (tmp / "sparse" / "0").mkdir(parents=True)
        rec.write_binary(str(tmp / "sparse" / "0"))
        write_ply(tmp / "sparse.ply", xyz, np.tile(grey, (len(xyz), 1)), comments=[f"crs {crs}", "truth"])
        write_georef(tmp, Georef(crs=crs, origin=origin.tolist(), georeferenced_by="truth"))
        summary = {
            "registered": len(keys), "total": len(keys), "reprojection_px": 0.0, "gcp_rmse_m": 0.0,
            "checkpoint_rmse_m": 0.0, "seconds": 0.0, "points": n, "georeferenced_by": "truth",
        }
        write_summary(tmp, ReconstructionSummary(summary))
    manifest = project.manifest()
    root = str(project.root) + "/"
    prints = {k[len(root):] if k.startswith(root) else k: v for k, v in fingerprint_paths([out]).items()}
    manifest.set("reconstruct", StageRecord("done", "truth", {}, outputs=prints, started=time.time(), summary=summary))
    return out
