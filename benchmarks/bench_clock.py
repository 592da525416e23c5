"""Benchmark of issue 15's reconstruct side: the clock offset fitted to the GCPs, over several campaigns.

Usage::

    python benchmarks/bench_clock.py [--seeds 1 2 3] [--errors 0 0.25 0.5 -0.5] [--speed-variation 0 0.08] [--keep DIR]
    python benchmarks/bench_clock.py --pending [--late 0 4 -4] [--seeds 1 2 3]   # no sync source, GCPs fix the clock
    python benchmarks/bench_clock.py --curve [--speeds 30 10] [--seeds 1 2]       # constant speed on a curve: heading-rate sync

For every seed and speed variation (0: constant speed, the paper's choice)
a ``test-recon``-like campaign (36 m at 10 km/h, a target every 6 m) is
simulated; then per clock error the clock is set by hand (``ingest.clock_offset_s``
= truth + error, no sigma: a loose prior) and calibrate, ingest, keyframes,
reconstruct run.  Printed per run: the final offset minus the truth (ms), its
sigma, the fitted GNSS sigma, the check-point RMSE; then the WORST run of all
(largest |clock error|, largest check-point RMSE), not the mean.

``--pending``: issue 15's constant-speed campaigns with GCPs and no creation
time (18 km/h, no speed variation): no clock is set, ingest finds no sync
source and goes on with a provisional clock (``none-gcp-pending``), which
reconstruct fits to the GCPs.  ``--late`` seconds are cut from the start
(negative: the end) of the NMEA log, so that the provisional clock (the video
in the middle of the log) is off by about half that.  Measured (``--pending
--seeds 1 2 3 --late 3``, provisional clock 1.46-1.51 s off): clock +2.55,
+3.77, -0.04 ms, check points 0.0165, 0.0147, 0.0266 m (worst 3.77 ms and
0.0266 m; seed 3 leaves out GCP 6, seen in 3 far key frames).  Figures of
the issue: |clock error| <= 5 ms and check points <= 0.03 m.

``--curve``: constant speed on ``test-curve``'s corridor (60 m, a 300 m
curve between two transitions), no creation time, no clock set: ingest's
sync comes from the heading rate (the curve's entry and exit).  Printed per
run besides the above: ingest's sync error and its sigma, and the error in
sigmas (honest: within about 2); then the worst of those too.  Measured
(``--curve --speeds 30 --seeds 1``, a target every 10 m): sync -0.181 s
(0.36 sigma), clock after reconstruct +0.30 ms, check points 0.0110 m, the
GCP adjustment converged in 25 evaluations.  With the preset's 25 m spacing
(2 GCPs, no clock fit) the check points were 1.48 m with every stage done;
reconstruct now stops there ("the final model misses its own GCPs by 0.68 m
RMS ... the clock offset (heading_rate, +/-0.50 s) was not fitted to them").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import tempfile
import time
from pathlib import Path


def _trim_log(nmea: Path, out: Path, late_s: float) -> Path:
    """A copy of an NMEA log without its first ``late_s`` seconds (negative: its last ``-late_s``)."""
    lines = nmea.read_text().splitlines()

    def sec(line: str) -> float:
        f = line.split(",")[1]
        return int(f[:2]) * 3600 + int(f[2:4]) * 60 + float(f[4:])

    times = [sec(ln) for ln in lines if ln.startswith(("$GPGGA", "$GPRMC"))]
    lo, hi = min(times), max(times)
    keep = [ln for ln in lines if not ln.startswith(("$GPGGA", "$GPRMC"))
            or (sec(ln) - lo >= late_s if late_s >= 0 else hi - sec(ln) >= -late_s)]
    out.write_text("\n".join(keep) + "\n")
    return out


def _one(campaign: Path, root: Path, error_s: float | None, late_s: float = 0.0, keep_log: bool = False) -> dict[str, float | str]:
    from railsight.config import settings_for_inputs
    from railsight.errors import RailsightError
    from railsight.io.campaign import read_campaign
    from railsight.pipeline import run_stage, stage_by_name
    from railsight.project import create_project

    truth = float(json.loads((campaign / "truth/world.json").read_text())["clock_offset_s"])
    settings = settings_for_inputs(campaign=read_campaign(campaign))
    if error_s is not None:
        settings = settings.model_copy(update={"ingest": settings.ingest.model_copy(update={"clock_offset_s": truth + error_s})})
    elif not keep_log:
        log = _trim_log(campaign / "gnss.nmea", root.parent / f"{root.name}.nmea", late_s)
        settings = settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"gnss": [str(log)]})})
    project = create_project(root, settings)
    t0 = time.time()
    try:
        for name in ("calibrate", "ingest", "keyframes", "reconstruct"):
            run_stage(stage_by_name(name), project, settings)
    except RailsightError as exc:
        return {"failed": str(exc), "seconds": time.time() - t0}
    s = json.loads((root / "reconstruction/summary.json").read_text())
    sync = json.loads((root / "ingest/ingest.json").read_text())["videos"][0]
    return {
        "sync_error_s": sync["clock_offset_s"] - truth, "sync_sigma_s": sync["clock_sigma_s"], "sync_source": sync["clock_source"],
        "iterations": max(
            (int(m.get("iterations", -1)) for m in (json.loads((root / "reconstruction/georef.json").read_text()).get("gcp") or {})
             .get("bundle_adjustment", {}).values() if isinstance(m, dict)), default=-1,
        ),
        "prior_error_s": s["clock_prior_s"] - truth, "prior_source": s["clock_prior_source"],
        "clock_error_ms": (s["clock_offset_s"] - truth) * 1000, "clock_sigma_ms": (s.get("clock_sigma_s") or math.nan) * 1000,
        "gnss_sigma_m": s.get("gnss_sigma_m") or math.nan, "checkpoint_rmse_m": s.get("checkpoint_rmse_m") or math.nan,
        "rejected": len(s.get("gcps_rejected") or []), "seconds": time.time() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--errors", type=float, nargs="+", default=[0.0, 0.25, 0.5, -0.5])
    ap.add_argument("--speed-variation", type=float, nargs="+", default=[0.0, 0.08])
    ap.add_argument("--keep", type=Path, default=None, help="work folder to keep (default: a temporary one)")
    ap.add_argument("--pending", action="store_true", help="constant speed, no creation time, no clock set: the GCPs fix it")
    ap.add_argument("--late", type=float, nargs="+", default=[0.0, 4.0, -4.0], help="with --pending: seconds cut from the log's start (<0: end)")
    ap.add_argument("--curve", action="store_true", help="constant speed on a curved corridor, no creation time, no clock set")
    ap.add_argument("--speeds", type=float, nargs="+", default=[30.0, 10.0], help="with --curve: train speeds (km/h)")
    ap.add_argument("--gcp-spacing", type=float, default=10.0, help="with --curve: metres between targets (the preset's 25 m leaves 2 GCPs)")
    args = ap.parse_args()
    if args.curve:
        _curve(args)
        return
    if args.pending:
        args.speed_variation = [0.0]

    from railsight.sim.campaign import simulate_campaign
    from railsight.sim.presets import campaign_spec

    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_clock_"))
    rows = []
    for seed in args.seeds:
        for var in args.speed_variation:
            spec = dataclasses.replace(campaign_spec("test-recon"), seed=seed, speed_variation=var)
            if args.pending:
                spec = dataclasses.replace(spec, speed_kph=18.0, creation_time="absent")
            camp = root / f"camp_s{seed}_v{var:g}{'_pending' if args.pending else ''}"
            if not (camp / "campaign.json").is_file():
                simulate_campaign(camp, spec, overwrite=True)
            for err in (args.late if args.pending else args.errors):
                if args.pending:
                    r = _one(camp, root / f"p_s{seed}_pending_late{err:+g}", None, late_s=err)
                else:
                    r = _one(camp, root / f"p_s{seed}_v{var:g}_e{err:+g}", err)
                r.update(seed=seed, speed_variation=var, error_s=err)
                rows.append(r)
                if "failed" in r:
                    print(f"seed {seed} var {var:g} error {err:+.2f} s: FAILED {r['failed']}", flush=True)
                else:
                    print(f"seed {seed} var {var:g} {'late' if args.pending else 'error'} {err:+.2f} s: "
                          f"prior {r['prior_error_s']:+.3f} s ({r['prior_source']}), clock {r['clock_error_ms']:+.2f} ms (sigma {r['clock_sigma_ms']:.2f}), "
                          f"GNSS sigma {r['gnss_sigma_m']:.3f} m, check points {r['checkpoint_rmse_m']:.4f} m, "
                          f"rejected GCPs {r['rejected']}, GCP adjustment {r['iterations']} evaluations, {r['seconds']:.0f} s", flush=True)
    ok = [r for r in rows if "failed" not in r]
    print(f"\n{len(rows)} runs, {len(rows) - len(ok)} failed")
    if ok:
        wc = max(ok, key=lambda r: abs(r["clock_error_ms"]))
        wp = max(ok, key=lambda r: r["checkpoint_rmse_m"])
        print(f"worst clock: {wc['clock_error_ms']:+.2f} ms (seed {wc['seed']}, var {wc['speed_variation']:g}, error {wc['error_s']:+g} s); figure <= 5 ms")
        print(
            f"worst check points: {wp['checkpoint_rmse_m']:.4f} m (seed {wp['seed']}, var {wp['speed_variation']:g}, "
            f"error {wp['error_s']:+g} s); figure <= 0.03 m"
        )
    print(f"work folder: {root}")


def _curve(args: argparse.Namespace) -> None:
    """``--curve``: the heading-rate sync before reconstruct, and the clock after it, worst case printed."""
    from railsight.sim.campaign import simulate_campaign
    from railsight.sim.presets import campaign_spec

    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_clock_curve_"))
    rows = []
    for seed in args.seeds:
        for kph in args.speeds:
            spec = dataclasses.replace(
                campaign_spec("test-curve"), seed=seed, speed_kph=kph, speed_variation=0.0, creation_time="absent",
                gcp_spacing_m=args.gcp_spacing,
            )
            camp = root / f"curve_s{seed}_{kph:g}kph_gcp{args.gcp_spacing:g}m"
            if not (camp / "campaign.json").is_file():
                simulate_campaign(camp, spec, overwrite=True)
            r = _one(camp, root / f"p_{camp.name}", None, keep_log=True)
            r.update(seed=seed, kph=kph)
            rows.append(r)
            if "failed" in r:
                print(f"seed {seed} {kph:g} km/h: FAILED {r['failed']}", flush=True)
                continue
            print(
                f"seed {seed} {kph:g} km/h: sync {r['sync_error_s']:+.3f} s (sigma {r['sync_sigma_s']:.3f} s, "
                f"{abs(r['sync_error_s']) / r['sync_sigma_s']:.2f} sigma, {r['sync_source']}), clock after reconstruct "
                f"{r['clock_error_ms']:+.2f} ms, check points {r['checkpoint_rmse_m']:.4f} m, GCP adjustment "
                f"{r['iterations']} evaluations, {r['seconds']:.0f} s", flush=True,
            )
    ok = [r for r in rows if "failed" not in r]
    print(f"\n{len(rows)} runs, {len(rows) - len(ok)} failed")
    if ok:
        ws = max(ok, key=lambda r: abs(r["sync_error_s"]) / r["sync_sigma_s"])
        wc = max(ok, key=lambda r: abs(r["clock_error_ms"]))
        wp = max(ok, key=lambda r: r["checkpoint_rmse_m"])
        print(f"worst sync: {ws['sync_error_s']:+.3f} s = {abs(ws['sync_error_s']) / ws['sync_sigma_s']:.2f} sigma "
              f"(seed {ws['seed']}, {ws['kph']:g} km/h); honest within about 2 sigma")
        print(f"worst clock: {wc['clock_error_ms']:+.2f} ms (seed {wc['seed']}, {wc['kph']:g} km/h); figure <= 5 ms")
        print(f"worst check points: {wp['checkpoint_rmse_m']:.4f} m (seed {wp['seed']}, {wp['kph']:g} km/h); figure <= 0.03 m")
    print(f"work folder: {root}")


if __name__ == "__main__":
    main()
