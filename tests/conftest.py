"""Shared test fixtures: paths to the real data beside the project."""

from __future__ import annotations

from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = PROJECT_ROOT / ".." / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real-data folder ``../shared/data``; skips the test when a clone has none."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent (only the project's own machines have the real test data)")
    return SHARED_DATA.resolve()


def _campaign_once(tmp_path_factory: pytest.TempPathFactory, preset: str) -> Path:
    """Simulate ``preset`` once per test run and return its folder.

    Under pytest-xdist the workers share the run's base folder and take turns
    through a lock, so only the first one renders.
    """
    import fcntl
    import os

    from railsight.sim.campaign import simulate_campaign
    from railsight.sim.presets import campaign_spec

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    out = shared / f"campaign-{preset}"
    with open(shared / f"campaign-{preset}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (out / "campaign.json").is_file():
            simulate_campaign(out, campaign_spec(preset), overwrite=True)
    return out


@pytest.fixture(scope="session")
def small_campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``test-small`` preset: 40 m straight at 20 km/h, half-resolution video. Tests must not modify it."""
    return _campaign_once(tmp_path_factory, "test-small")


@pytest.fixture(scope="session")
def recon_campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``test-recon`` preset: 36 m straight at 10 km/h, a target every 6 m. Tests must not modify it."""
    return _campaign_once(tmp_path_factory, "test-recon")


@pytest.fixture(scope="session")
def hero5_chessboards():  # type: ignore[no-untyped-def]
    """22 chessboard views through the paper's lens at 1920×1080 (seed 0), rendered once per worker."""
    from railsight.core.lens import PAPER_HERO5
    from railsight.sim.chessboard import render_chessboards

    return render_chessboards(PAPER_HERO5, n_views=22, seed=0, supersample=3)
