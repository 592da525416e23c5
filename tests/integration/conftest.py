"""Simulated campaigns shared by the integration tests (simulated once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from railsight.sim.campaign import simulate_campaign
from railsight.sim.presets import campaign_spec


@pytest.fixture(scope="session")
def small_campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``test-small`` preset: 40 m straight at 20 km/h, half-resolution video."""
    out = tmp_path_factory.mktemp("campaigns") / "small"
    simulate_campaign(out, campaign_spec("test-small"))
    return out
