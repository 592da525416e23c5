"""Time `railsight simulate` on a preset (default: demo) and print frames per second.

Usage: .venv/bin/python benchmarks/bench_simulate.py [PRESET] [OUT_DIR]

The issue's target: the demo preset simulates in <= 3 minutes on the 2-core
machine. The figure printed includes rendering, H.264 encoding, the
chessboard photos and every table.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

from railsight.sim.campaign import simulate_campaign
from railsight.sim.presets import campaign_spec


def main() -> None:
    preset = sys.argv[1] if len(sys.argv) > 1 else "demo"
    out = Path(sys.argv[2]) if len(sys.argv) > 2 else Path(tempfile.mkdtemp()) / "campaign"
    spec = campaign_spec(preset)
    started = time.perf_counter()
    summary = simulate_campaign(out, spec, overwrite=True)
    seconds = time.perf_counter() - started
    width = round(1920 * spec.image_scale)
    print(f"preset {preset}: {summary.frames} frames at {width} px wide, {summary.duration_s:.1f} s of video")
    print(f"simulate: {seconds:.1f} s in all, {summary.frames / seconds:.2f} frames/s")
    print(f"target <= 180 s: {'met' if seconds <= 180 else 'missed'} (ratio {seconds / 180:.2f})")
    print(f"written to {out}")


if __name__ == "__main__":
    main()
