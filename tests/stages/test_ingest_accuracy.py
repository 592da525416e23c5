"""Ingest accuracy on a simulated campaign (``test-small``: RTK GNSS, straight line).

Slow (the simulation renders the video, about a minute on 2 cores).  The
``test-small`` run is at constant speed, where the video clock cannot be
matched to GNSS by speed, so the clock offset is given from the truth and
the positions are checked; automatic synchronisation is checked to fail with
the clear message asking for ``ingest.clock_offset_s``.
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

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sim = pytest.importorskip("railsight.sim.campaign")
    from railsight.sim.presets import campaign_spec

    out = tmp_path_factory.mktemp("sim") / "campaign"
    sim.simulate_campaign(out, campaign_spec("test-small"), None, overwrite=True)
    return out


def _project(root: Path, campaign: Path, **ingest: object):  # type: ignore[no-untyped-def]
    settings = settings_for_inputs(campaign=read_campaign(campaign))
    if ingest:
        settings = settings.model_copy(update={"ingest": settings.ingest.model_copy(update=ingest)})
    return create_project(root, settings), settings


def test_positions_within_5_cm_of_truth(campaign: Path, tmp_path: Path) -> None:
    world = json.loads((campaign / "truth" / "world.json").read_text())
    project, settings = _project(tmp_path / "p", campaign, clock_offset_s=world["clock_offset_s"])
    run_stage(stage_by_name("ingest"), project, settings, force=True)
    with open(project.root / "ingest" / "frames.csv", newline="") as fh:
        frames = list(csv.DictReader(fh))
    with open(campaign / "truth" / "poses.csv", newline="") as fh:
        truth = {int(r["frame"]): r for r in csv.DictReader(fh)}
    assert len(frames) == len(truth)
    assert all(r["gnss_ok"] == "true" for r in frames)
    d = np.array([[float(r[k]) - float(truth[int(r["frame"])][k]) for k in ("e", "n", "h")] for r in frames])
    assert np.sqrt((d * d).sum(axis=1).mean()) < 0.05


def test_constant_speed_sync_asks_for_the_offset(campaign: Path, tmp_path: Path) -> None:
    project, settings = _project(tmp_path / "p", campaign)
    with pytest.raises(ProcessingError, match="clock_offset_s"):
        run_stage(stage_by_name("ingest"), project, settings, force=True)
