"""Renderer tests: agreement with the camera model, determinism, field stop, features."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from railsight.core.lens import PAPER_HERO5, CameraModel, project_camera_points
from railsight.errors import ParameterError
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.motion import Motion, MotionSpec
from railsight.sim.render import Renderer, RenderSettings, render_sequence
from railsight.sim.world import GaugeDefect, World, WorldSpec

SHARP = RenderSettings(read_noise=0.0, shot_noise=0.0, exposure_s=0.0)


def _project(points: np.ndarray, center: np.ndarray, rot: np.ndarray, cam: CameraModel) -> np.ndarray:
    uv, ok = project_camera_points((np.asarray(points) - center) @ rot.T, cam)
    assert ok.all()
    return uv


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    m = uv.astype(np.float32).reshape(1, -1, 2)
    return cv2.remap(img.astype(np.float32), m[..., 0], m[..., 1], cv2.INTER_LINEAR).ravel()


def _crossing(img: np.ndarray, a: np.ndarray, b: np.ndarray, level: float | None = None, n: int = 400) -> np.ndarray:
    """Image point where the intensity along the segment a→b first crosses ``level`` (default mid of ends)."""
    f = np.linspace(0.0, 1.0, n)
    pts = a[None, :] + f[:, None] * (b - a)[None, :]
    prof = _bilinear(img, pts)
    if level is None:
        level = 0.5 * (np.median(prof[: n // 8]) + np.median(prof[-n // 8 :]))
    sgn = np.sign(prof - level)
    k = int(np.flatnonzero(sgn[1:] != sgn[:-1])[0])
    t = (level - prof[k]) / (prof[k + 1] - prof[k])
    return pts[k] + t * (pts[k + 1] - pts[k])


@pytest.fixture(scope="module")
def full_frame() -> tuple[World, np.ndarray, np.ndarray, np.ndarray, Renderer]:
    world = World(WorldSpec(alignment=AlignmentSpec(length_m=300.0, radius_m=None), target_spacing_m=25.0,
                            target_start_m=13.0, seed=3))
    motion = Motion(world.alignment, MotionSpec(speed_kph=20.0, seed=3))
    c, r = motion.pose_at(motion.time_at_chainage(6.5))
    rend = Renderer(world, PAPER_HERO5, SHARP)
    img, _, _ = rend.render_truth(c, r)
    gray = img.mean(axis=2)
    return world, c, r, gray, rend


def test_target_edges_and_corners_agree_with_the_camera_model(full_frame) -> None:
    """Black-square edges of the nearest target, found in the image, lie within 0.5 px of the projection."""
    world, c, r, gray, _ = full_frame
    target = world.targets[0]
    corners = target.corners
    centre = corners.mean(axis=0)
    lines = []
    errs = []
    for k in range(4):
        p0, p1 = corners[k], corners[(k + 1) % 4]
        edge = p1 - p0
        out = (0.5 * (p0 + p1) - centre)
        out /= np.linalg.norm(out)
        pts = []
        for f in np.linspace(0.2, 0.8, 9):
            q = p0 + f * edge
            a, b, qq = _project(np.array([q - 0.045 * out, q + 0.045 * out, q]), c, r, PAPER_HERO5)
            found = _crossing(gray, a, b)
            d = b - a
            dirn = d / np.linalg.norm(d)
            # Error across the edge (along the sampling direction): the edge's own direction is free.
            errs.append(abs(np.dot(found - qq, dirn)))
            pts.append(found)
        pts = np.array(pts)
        mean = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - mean)
        lines.append((mean, vt[0]))
    assert max(errs) < 0.5, errs
    est = []
    for k in range(4):
        (m0, d0), (m1, d1) = lines[(k - 1) % 4], lines[k]
        ab = np.linalg.solve(np.column_stack([d0, -d1]), m1 - m0)
        est.append(m0 + ab[0] * d0)
    uv = _project(corners, c, r, PAPER_HERO5)
    corner_err = np.linalg.norm(np.array(est) - uv, axis=1)
    assert corner_err.max() < 0.5, corner_err
    # The standard detector finds the right marker near the truth too (its own corner
    # refinement on a foreshortened marker is the limit here, hence the looser bound).
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    found, ids, _ = det.detectMarkers(np.clip(gray + 0.5, 0, 255).astype(np.uint8))
    assert ids is not None and target.id in ids.ravel()
    cc = found[list(ids.ravel()).index(target.id)].reshape(4, 2)
    assert np.linalg.norm(cc - uv, axis=1).max() < 1.5


@pytest.fixture(scope="module")
def curve_frame() -> tuple[World, np.ndarray, np.ndarray, np.ndarray, Renderer]:
    world = World(WorldSpec(alignment=AlignmentSpec(length_m=300.0, radius_m=300.0, lead_in_m=20.0,
                                                    transition_m=40.0), seed=3))
    motion = Motion(world.alignment, MotionSpec(speed_kph=20.0, seed=3))
    c, r = motion.pose_at(motion.time_at_chainage(45.0))  # in the transition, the curve ahead
    rend = Renderer(world, PAPER_HERO5, SHARP)
    img, _, _ = rend.render_truth(c, r)
    return world, c, r, img.mean(axis=2), rend


def _rail_edges_agree(frame, ahead_m: float) -> None:
    world, c, r, gray, _ = frame
    al = world.alignment
    hint = float(al.s[np.argmin((al.e - c[0]) ** 2 + (al.n - c[1]) ** 2)])
    s_cam, _ = al.to_track(np.array([c[0]]), np.array([c[1]]), s_hint=hint)
    s = float(s_cam[0]) + ahead_m
    w2 = 0.5 * world.spec.rail_head_width_m
    for side, sign in (("left", 1.0), ("right", -1.0)):
        dr = float(world.rail_offset(0, side, np.array([s]))[0])
        edge_d = dr - sign * w2  # inner edge (towards the track centre)
        pts = al.offset_points(np.full(3, s), np.array([dr, edge_d - sign * 0.02, edge_d]), np.zeros(3))
        a, b, q = _project(pts, c, r, PAPER_HERO5)
        found = _crossing(gray, a, b)
        dirn = (b - a) / np.linalg.norm(b - a)
        err = abs(np.dot(found - q, dirn))
        assert err < 0.5, (side, ahead_m, err)


@pytest.mark.parametrize("ahead_m", [5.0, 10.0, 20.0, 40.0])
def test_rail_head_edges_agree_with_the_camera_model(full_frame, ahead_m: float) -> None:
    """The inner top edge of each rail head lies within 0.5 px of its projection at several ranges."""
    _rail_edges_agree(full_frame, ahead_m)


@pytest.mark.parametrize("ahead_m", [5.0, 10.0, 20.0, 40.0])
def test_rail_head_edges_agree_on_a_curve(curve_frame, ahead_m: float) -> None:
    """Same on a clothoid / 300 m curve, where the track coordinates need the Newton refinement."""
    _rail_edges_agree(curve_frame, ahead_m)


def small_setup(second: str | None = None, radius: float | None = 300.0):
    world = World(WorldSpec(alignment=AlignmentSpec(length_m=600.0, radius_m=radius), second_track=second,
                            gauge_defects=(GaugeDefect(chainage_m=120.0),), seed=5))
    motion = Motion(world.alignment, MotionSpec(speed_kph=40.0, seed=5))
    cam = PAPER_HERO5.scaled(0.25)
    return world, motion, cam


def test_same_seed_same_frame_and_noise_is_seeded() -> None:
    world, motion, cam = small_setup()
    t = 3.0
    c, r = motion.pose_at(t)
    a = Renderer(world, cam).render(c, r, frame_index=4, pose_fn=motion.pose_at, time_s=t)
    world2, motion2, _ = small_setup()
    b = Renderer(world2, cam).render(*motion2.pose_at(t), frame_index=4, pose_fn=motion2.pose_at, time_s=t)
    assert a.dtype == np.uint8 and a.shape == (cam.height, cam.width, 3)
    assert np.array_equal(a, b)
    other = Renderer(world, cam).render(c, r, frame_index=5, pose_fn=motion.pose_at, time_s=t)
    assert not np.array_equal(a, other)


def test_field_stop_is_black_and_exposed() -> None:
    world, motion, cam = small_setup()
    rend = Renderer(world, cam)
    img = rend.render(*motion.pose_at(1.0))
    assert 0 < rend.field_stop_radius < 0.72
    assert not rend.field_mask.all()
    assert (img[~rend.field_mask] == 0).all()
    assert img[rend.field_mask].mean() > 60


def test_scene_content_curve_and_second_track() -> None:
    world, motion, cam = small_setup(second="left")
    rend = Renderer(world, cam, SHARP)
    _, tmap, mat = rend.render_truth(*motion.pose_at(6.0))
    from railsight.sim import render as R

    present = set(np.unique(mat).tolist())
    for m in (R.SKY, R.BALLAST, R.SLEEPER_TOP, R.RAIL_TOP, R.RAIL_FACE, R.FIELD):
        assert m in present
    # Both tracks' rails are visible: rail-top pixels left and right of the image centre line of track 1.
    cols = np.flatnonzero((mat == R.RAIL_TOP).any(axis=0))
    assert np.ptp(cols) > cam.width * 0.2
    assert np.isfinite(tmap[mat == R.BALLAST]).all()


def test_motion_blur_smooths_the_near_field() -> None:
    world, motion, cam = small_setup(radius=None)
    t = 4.0
    c, r = motion.pose_at(t)
    sharp = Renderer(world, cam, SHARP).render(c, r)
    blurred = Renderer(world, cam, RenderSettings(read_noise=0.0, shot_noise=0.0, exposure_s=1 / 60)).render(
        c, r, pose_fn=motion.pose_at, time_s=t
    )
    rows = slice(int(cam.height * 0.85), int(cam.height * 0.95))
    g0 = np.abs(np.diff(sharp[rows].astype(float), axis=0)).mean()
    g1 = np.abs(np.diff(blurred[rows].astype(float), axis=0)).mean()
    assert g1 < 0.9 * g0


def test_render_sequence_and_bad_settings() -> None:
    world, motion, cam = small_setup()
    tr = motion.trajectory(np.arange(3) / 30.0)
    frames = list(render_sequence(world, zip(tr.center, tr.rotation), cam, times=tr.time_s, pose_fn=motion.pose_at))
    assert len(frames) == 3 and all(f.shape == (cam.height, cam.width, 3) for f in frames)
    with pytest.raises(ParameterError, match="exposure_s"):
        Renderer(world, cam, RenderSettings(exposure_s=-1.0))


def test_process_pool_gives_the_same_frames() -> None:
    world, motion, cam = small_setup()
    tr = motion.trajectory(np.array([2.0, 2.0 + 1 / 30]))
    kw = dict(times=tr.time_s, pose_fn=motion.pose_at)
    one = list(render_sequence(world, zip(tr.center, tr.rotation), cam, **kw))
    two = list(render_sequence(world, zip(tr.center, tr.rotation), cam, workers=2, **kw))
    assert all(np.array_equal(a, b) for a, b in zip(one, two))
