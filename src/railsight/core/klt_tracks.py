"""Feature tracks through a sequence of images by pyramidal Lucas-Kanade (KLT) optical flow.

A locomotive's key frames are a continuous sequence: each sees most of the
ground the previous one saw, a little closer.  Following corners from one key
frame to the next with OpenCV's pyramidal KLT (forward and backward, so a track
that does not come back to where it started is cut) replaces SIFT on every key
frame plus matching: the tracks are the matches, already chained.

The start of each point's search is predicted from the previous pair's motion
(a homography fitted to its flow: the ground is nearly a plane and the train's
motion changes slowly), so near-ground points that move far between key frames
are still found at a few pyramid levels.  New corners are detected where the
mask allows and no live track is near.

Pixel coordinates are OpenCV's (pixel centres at integers).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["KltParams", "Tracks", "track_sequence"]


@dataclass(frozen=True)
class KltParams:
    """Parameters of :func:`track_sequence`.

    Attributes
    ----------
    max_corners
        Most live tracks per image (new corners fill up to this).
    quality
        ``cv2.goodFeaturesToTrack`` quality level (fraction of the best corner's score).
    min_distance_px
        Smallest distance between corners, and from a new corner to a live track.
    window_px
        Side of the KLT search window.
    levels
        Pyramid levels above the full image (each halves it).
    fb_max_px
        Largest forward-backward disagreement a tracked point may have.
    border_px
        Points closer than this to the image border are dropped.
    """

    max_corners: int = 1500
    quality: float = 0.005
    min_distance_px: float = 8.0
    window_px: int = 15
    levels: int = 3
    fb_max_px: float = 0.5
    border_px: float = 4.0


@dataclass
class Tracks:
    """Track observations, one row per (image, track).

    Attributes
    ----------
    image
        ``(M,)`` index of the image in the sequence.
    track
        ``(M,)`` track id (0 .. ``n_tracks`` - 1), each seen in two or more images.
    uv
        ``(M, 2)`` pixel position (OpenCV convention).
    n_images
        Images in the sequence.
    """

    image: NDArray[np.int64]
    track: NDArray[np.int64]
    uv: NDArray[np.float64]
    n_images: int

    @property
    def n_tracks(self) -> int:
        """Number of tracks."""
        return int(self.track.max()) + 1 if len(self.track) else 0

    def common(self, a: int, b: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
        """The pixels of the tracks seen in both images ``a`` and ``b``: ``(uv_a, uv_b, track ids)``."""
        ma, mb = self.image == a, self.image == b
        ta, tb = self.track[ma], self.track[mb]
        both, ia, ib = np.intersect1d(ta, tb, assume_unique=True, return_indices=True)
        return self.uv[ma][ia], self.uv[mb][ib], both.astype(np.int64)


def _detect(gray: NDArray[np.uint8], mask: NDArray[np.uint8] | None, live: NDArray[np.float64], want: int, p: KltParams) -> NDArray[np.float64]:
    import cv2

    if want <= 0:
        return np.zeros((0, 2))
    m = np.full(gray.shape, 255, np.uint8) if mask is None else mask.copy()
    r = max(int(round(p.min_distance_px)), 1)
    for x, y in np.round(live).astype(int):
        cv2.circle(m, (int(x), int(y)), r, 0, -1)
    pts = cv2.goodFeaturesToTrack(gray, maxCorners=want, qualityLevel=p.quality, minDistance=p.min_distance_px, mask=m, blockSize=7)
    return np.zeros((0, 2)) if pts is None else np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def _inside(uv: NDArray[np.float64], shape: tuple[int, ...], mask: NDArray[np.uint8] | None, border: float) -> NDArray[np.bool_]:
    h, w = shape[:2]
    ok = (uv[:, 0] >= border) & (uv[:, 1] >= border) & (uv[:, 0] <= w - 1 - border) & (uv[:, 1] <= h - 1 - border)
    if mask is not None and ok.any():
        ij = np.round(uv[ok]).astype(int)
        sub = mask[ij[:, 1], ij[:, 0]] > 0
        ok[np.flatnonzero(ok)[~sub]] = False
    return ok


def track_sequence(images: Iterable[tuple[NDArray[np.uint8], NDArray[np.uint8] | None]], params: KltParams | None = None) -> Tracks:
    """Follow corners through a sequence of grey images by KLT with a forward-backward check.

    Parameters
    ----------
    images
        ``(gray, mask)`` per image in sequence order; ``gray`` uint8 ``(H, W)``,
        ``mask`` uint8 (non-zero: where features may be) or None.  Consumed one
        at a time, so only two images are held.
    params
        :class:`KltParams`; defaults when None.

    Returns
    -------
    Tracks
        The observations of every track seen in two or more images, track ids
        renumbered from 0.
    """
    import cv2

    p = params or KltParams()
    win = (p.window_px, p.window_px)
    lk = dict(winSize=win, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))
    obs_img: list[NDArray[np.int64]] = []
    obs_trk: list[NDArray[np.int64]] = []
    obs_uv: list[NDArray[np.float64]] = []
    prev: NDArray[np.uint8] | None = None
    pts = np.zeros((0, 2))
    ids = np.zeros(0, np.int64)
    next_id = 0
    homography: NDArray[np.float64] | None = None
    n = 0
    for k, (gray, mask) in enumerate(images):
        n = k + 1
        if prev is not None and len(pts):
            p0 = pts.astype(np.float32).reshape(-1, 1, 2)
            guess = p0.copy()
            flags = 0
            if homography is not None:
                guess = cv2.perspectiveTransform(p0, homography).astype(np.float32)
                flags = cv2.OPTFLOW_USE_INITIAL_FLOW
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, gray, p0, guess, flags=flags, maxLevel=p.levels, **lk)  # type: ignore[call-overload]
            back, st_b, _ = cv2.calcOpticalFlowPyrLK(
                gray, prev, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, maxLevel=p.levels, **lk
            )  # type: ignore[call-overload]
            p1 = p1.reshape(-1, 2).astype(np.float64)
            fb = np.linalg.norm(back.reshape(-1, 2) - pts, axis=1)
            ok = (st.reshape(-1) == 1) & (st_b.reshape(-1) == 1) & (fb <= p.fb_max_px) & _inside(p1, gray.shape, mask, p.border_px)
            if ok.sum() >= 8:
                # The motion of this pair predicts the next one's.
                h_new, _ = cv2.findHomography(pts[ok], p1[ok], cv2.RANSAC, 3.0)
                homography = h_new if h_new is not None else None
            else:
                homography = None
            pts, ids = p1[ok], ids[ok]
        new = _detect(gray, mask, pts, p.max_corners - len(pts), p)
        pts = np.vstack([pts, new])
        ids = np.concatenate([ids, np.arange(next_id, next_id + len(new), dtype=np.int64)])
        next_id += len(new)
        obs_img.append(np.full(len(pts), k, np.int64))
        obs_trk.append(ids.copy())
        obs_uv.append(pts.copy())
        prev = gray
    if not obs_img:
        return Tracks(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), 0)
    img, trk, uv = np.concatenate(obs_img), np.concatenate(obs_trk), np.concatenate(obs_uv)
    counts = np.bincount(trk, minlength=next_id)
    keep = counts[trk] >= 2
    _, renum = np.unique(trk[keep], return_inverse=True)
    return Tracks(img[keep], renum.astype(np.int64), uv[keep], n)
