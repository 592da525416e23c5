"""Ingest accuracy on a simulated campaign (``test-small``: RTK GNSS, straight line).

The simulated driver's speed keeping varies by a few per cent, which is what
lets ingest match the video clock to GNSS time by speed.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from railsight.config import settings_for_inputs
from railsight.errors import ProcessingError
from railsight.io.campaign import read_campaign
from railsight.pipeline import run_stage, stage_by_name
from railsight.project import create_project
from railsight.sim.campaign import simulate_campaign
from railsight.sim.presets import campaign_spec

pytestmark = pytest.mark.slow


def _project(root: Path, campaign: Path, **ingest: object):  # type: ignore[no-untyped-def]
    settings = settings_for_inputs(campaign=read_campaign(campaign))
    if ingest:
        settings = settings.model_copy(update={"ingest": settings.ingest.model_copy(update=ingest)})
    return create_project(root, settings), settings


def test_clock_offset_and_positions_against_truth(small_campaign: Path, tmp_path: Path) -> None:
    world = json.loads((small_campaign / "truth" / "world.json").read_text())
    # Flow over every consecutive pair at 320 px: what a sub-frame sync needs (the
    # config's defaults, every 3rd pair at 160 px, give ~20-45 ms sigma at 20-40 km/h).
    project, settings = _project(tmp_path / "p", small_campaign)
    run_stage(stage_by_name("ingest"), project, settings, force=True)
    report = json.loads((project.root / "ingest" / "ingest.json").read_text())
    sync = report["videos"][0]
    assert sync["clock_method"] == "speed-correlation"
    offset = sync["clock_offset_s"]
    fps = world["spec"]["fps"]
    assert abs(offset - world["clock_offset_s"]) < 1.0 / fps
    assert 0 < sync["clock_sigma_s"] < 1.0 / fps
    with open(project.root / "ingest" / "frames.csv", newline="") as fh:
        frames = list(csv.DictReader(fh))
    with open(small_campaign / "truth" / "poses.csv", newline="") as fh:
        truth = {int(r["frame"]): r for r in csv.DictReader(fh)}
    assert len(frames) == len(truth)
    assert all(r["gnss_ok"] == "true" for r in frames)
    d = np.array([[float(r[k]) - float(truth[int(r["frame"])][k]) for k in ("e", "n", "h")] for r in frames])
    assert np.sqrt((d * d).sum(axis=1).mean()) < 0.05


def test_constant_speed_sync_asks_for_the_offset(tmp_path: Path) -> None:
    spec = campaign_spec("test-small", length_m=6.0, image_scale=0.25, calibration_views=6, speed_variation=0.0)
    simulate_campaign(tmp_path / "c", spec)
    project, settings = _project(tmp_path / "p", tmp_path / "c")
    with pytest.raises(ProcessingError, match="clock_offset_s"):
        run_stage(stage_by_name("ingest"), project, settings, force=True)
