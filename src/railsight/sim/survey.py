"""Simulated surveys: total-station rail check points and GCP coordinates.

Both return the noisy observations (what ``survey.csv`` / ``gcps.csv`` hold)
and the noise-free truth, as :class:`railsight.io.survey.SurveyPoints`.
No file I/O here; the campaign writer calls :func:`railsight.io.survey.write_survey_csv`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from railsight.core.metrics import sample_polyline
from railsight.errors import ParameterError
from railsight.io.survey import SurveyPoints

__all__ = ["simulate_gcp_survey", "simulate_rail_survey"]


def simulate_rail_survey(
    left_edge: ArrayLike,
    right_edge: ArrayLike,
    step_m: float = 5.0,
    sigma_h_m: float = 0.003,
    sigma_v_m: float = 0.003,
    seed: int = 0,
    id_prefix: str = "",
) -> tuple[SurveyPoints, SurveyPoints]:
    """Total-station check points on both rails' running edges every ``step_m``.

    Parameters
    ----------
    left_edge, right_edge
        ``(N, 3)`` running-edge polylines (``e, n, h`` at gauge height) of the
        left and right rail in the direction of increasing chainage.
    step_m
        Spacing along each rail (metres).
    sigma_h_m, sigma_v_m
        Survey noise σ per horizontal axis and vertical (≤ 5 mm is survey grade).
    seed
        Random seed.
    id_prefix
        Prefix of the ids (``{prefix}RL0001``, ``{prefix}RR0001``, ...).

    Returns
    -------
    observed, truth
        Noisy survey points (kinds ``rail_left`` / ``rail_right``) and the exact points.
    """
    if sigma_h_m < 0 or sigma_v_m < 0:
        raise ParameterError("survey noise σ must be >= 0")
    rng = np.random.default_rng(seed)
    obs_parts: list[SurveyPoints] = []
    truth_parts: list[SurveyPoints] = []
    for edge, kind, tag in ((left_edge, "rail_left", "RL"), (right_edge, "rail_right", "RR")):
        pts = sample_polyline(edge, step_m)
        m = pts.shape[0]
        ids = np.array([f"{id_prefix}{tag}{i + 1:04d}" for i in range(m)], dtype=str)
        kinds = np.full(m, kind)
        noise = rng.standard_normal((m, 3)) * np.array([sigma_h_m, sigma_h_m, sigma_v_m])
        noisy = pts + noise
        truth_parts.append(SurveyPoints(ids, pts[:, 0], pts[:, 1], pts[:, 2], kinds))
        obs_parts.append(SurveyPoints(ids, noisy[:, 0], noisy[:, 1], noisy[:, 2], kinds))
    return SurveyPoints.concat(obs_parts), SurveyPoints.concat(truth_parts)


def simulate_gcp_survey(
    centres: ArrayLike,
    ids: ArrayLike | None = None,
    check_every: int = 3,
    sigma_h_m: float = 0.01,
    sigma_v_m: float = 0.01,
    seed: int = 0,
) -> tuple[SurveyPoints, SurveyPoints]:
    """GNSS/total-station coordinates of ground-control target centres.

    Parameters
    ----------
    centres
        ``(N, 3)`` true target centres ``e, n, h``.
    ids
        Point ids (e.g. ArUco marker ids); default ``0 .. N-1``.
    check_every
        Every ``check_every``-th target (the 3rd, 6th, ...) is a ``check``
        point, the rest ``gcp``; 0 makes all of them GCPs.
    sigma_h_m, sigma_v_m
        Survey noise σ per horizontal axis and vertical.
    seed
        Random seed.

    Returns
    -------
    observed, truth
        Noisy points with kinds ``gcp`` / ``check``, and the exact centres.
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    n = c.shape[0]
    if check_every < 0:
        raise ParameterError(f"check_every {check_every} must be >= 0")
    pid = np.arange(n).astype(str) if ids is None else np.asarray(ids).astype(str).reshape(-1)
    if pid.shape[0] != n or len(set(pid.tolist())) != n:
        raise ParameterError("GCP ids must be unique, one per centre")
    kinds = np.full(n, "gcp", dtype="<U5")
    if check_every > 0:
        kinds[check_every - 1 :: check_every] = "check"
    rng = np.random.default_rng(seed)
    noisy = c + rng.standard_normal((n, 3)) * np.array([sigma_h_m, sigma_h_m, sigma_v_m])
    return (
        SurveyPoints(pid, noisy[:, 0], noisy[:, 1], noisy[:, 2], kinds),
        SurveyPoints(pid, c[:, 0], c[:, 1], c[:, 2], kinds),
    )
