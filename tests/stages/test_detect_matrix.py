"""Issue 14's figures on the 24-scene appearance matrix of :func:`railsight.sim.scenes.scene_matrix`.

Each scene is a seeded draw of everything a real orthomosaic of a railway
could look like (rail heads polished, dull or rust-dark, with or without the
foot; sleepers of three kinds lighter or darker than the ballast; ground,
shadows, mosaic artefacts, no-data bands or none; 3-band, 3-band with a
nodata value, RGBA; 8 or 16 bits; GSD 0.5-3 cm; any bearing; straight, curved,
two tracks), 15-25 m long.  ``railsight detect --ortho`` (its file entry
point, the railsight method, default settings) must on EVERY scene find
>= 98 % of the rail length, with the rail centre lines within 0.5 GSD RMS of
the truth, the gauge within 3 mm RMS (at 1 cm; scaled with the GSD beyond),
no false rail longer than 2 m, and every track.  The paper method is measured
on the same matrix by benchmarks/bench_detect_matrix.py.

The scenes the present detector still misses are listed in ``MISSED`` with
what they miss, as strict expected failures: they run, and one that starts
passing fails the suite until it is taken off the list.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.raw
import pytest
import shapely

from railsight.config import Settings
from railsight.sim.ortho import score_detection
from railsight.sim.scenes import describe, scene_matrix, write_scene
from railsight.stages.detect import detect_file

SCENES = scene_matrix(24, seed=0)

# Scenes that miss a figure with the present detector (measured; strict: one that starts passing must leave this list).
# What misses, as measured on the merged detector (found %, RMSE in GSD, gauge RMSE mm), or the step that lost the rails.
MISSED = {
    "scene-1": "gauge 5.3 mm at 0.89 cm (found 99.7 %, RMSE 0.29 GSD, gauge 5.3 mm, bias -4.5)",
    "scene-2": "found 97.0 % at 1.22 cm (found 97.0 %, RMSE 0.04 GSD, gauge 1.4 mm, bias -1.2)",
    "scene-3": "found 88.5 %; gauge 4.8 mm at 0.65 cm (found 88.5 %, RMSE 0.11 GSD, gauge 4.8 mm, bias -4.8): polished band off the head's centre, foot visible",
    "scene-7": "found 97.4 %; RMSE 1.44 GSD; gauge 10.3 mm at 0.70 cm (found 97.4 %, RMSE 1.44 GSD, gauge 10.3 mm, bias +7.0)",
    "scene-8": "found 85.7 %; gauge 6.8 mm at 1.81 cm (found 85.7 %, RMSE 0.14 GSD, gauge 6.8 mm, bias -3.0)",
    "scene-9": "gauge 4.1 mm at 0.61 cm (found 99.7 %, RMSE 0.20 GSD, gauge 4.1 mm, bias +4.1)",
    "scene-10": "found 95.0 % at 2.78 cm (found 95.0 %, RMSE 0.05 GSD, gauge 6.9 mm, bias -4.7)",
    "scene-11": "RMSE 1.06 GSD; gauge 34.0 mm at 1.83 cm (found 98.4 %, RMSE 1.06 GSD, gauge 34.0 mm, bias -20.5)",
    "scene-12": "found 93.0 %; RMSE 0.53 GSD; gauge 26.9 mm at 2.90 cm (found 93.0 %, RMSE 0.53 GSD, gauge 26.9 mm, bias -26.5)",
    "scene-13": "nothing at 1.21 cm (98.4 % found when the holes beside the heads take the local mean, which put false defect stretches on the demo's ortho)",
    "scene-18": "gauge 5.7 mm at 1.25 cm (found 98.1 %, RMSE 0.12 GSD, gauge 5.7 mm, bias +5.7)",
    "scene-19": "nothing at 2.59 cm: lost at the bootstrap (no heads paired on the grey)",
    "scene-20": "found 97.2 %; RMSE 0.53 GSD; gauge 5.9 mm at 0.88 cm (found 97.2 %, RMSE 0.53 GSD, gauge 5.9 mm, bias +5.9): polished band at the gauge-side edge, filled no-data beside it",
    "scene-22": "found 49.6 %; gauge 8.8 mm; 1 of 2 tracks at 1.19 cm (found 49.6 %, RMSE 0.17 GSD, gauge 8.8 mm, bias -8.8)",
    "scene-23": "gauge 9.0 mm at 0.98 cm (found 100.0 %, RMSE 0.36 GSD, gauge 9.0 mm, bias -8.9): polished band off the head's centre, head top as bright as the ground beside it",
}


def _param(scene):  # type: ignore[no-untyped-def]
    why = MISSED.get(scene.name)
    marks = [pytest.mark.xfail(strict=True, raises=AssertionError, reason=f"issue 14 open: {why}")] if why else []
    return pytest.param(scene, id=scene.name, marks=marks)


def _layer(path: Path, name: str) -> tuple[list, dict[str, np.ndarray]]:
    if name not in {str(n) for n, _ in pyogrio.list_layers(str(path))}:
        return [], {}
    meta, _, wkb, values = pyogrio.raw.read(str(path), layer=name)
    geoms = list(shapely.from_wkb(wkb)) if wkb is not None else []
    return geoms, {str(k): np.asarray(v) for k, v in zip(meta["fields"], values, strict=True)}


@pytest.mark.parametrize("scene", [_param(s) for s in SCENES])
def test_detect_finds_every_rail_whatever_the_look(scene, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    truth = write_scene(scene, tmp_path / "ortho.tif")
    result = detect_file(tmp_path / "ortho.tif", tmp_path / "out", Settings())
    rails, _ = _layer(tmp_path / "out" / "rails.gpkg", "rails")
    points, gattr = _layer(tmp_path / "out" / "rails.gpkg", "gauge")
    gxy = shapely.get_coordinates(np.asarray(points, dtype=object)) if points else np.zeros((0, 2))
    sc = score_detection(truth, [shapely.get_coordinates(g) for g in rails], gxy, gattr.get("gauge_mm", np.zeros(0)))
    what = f"{scene.name} ({describe(scene)}): {sc}; warnings {result.warnings}"
    tracks = 1 if scene.world.second_track is None else 2
    assert result.summary["tracks"] == tracks, what
    assert sc.found_percent >= 98.0, what
    assert sc.rail_rmse_gsd <= 0.5, what
    assert sc.gauge_rmse_mm <= 3.0 * max(1.0, scene.ortho.gsd_m / 0.01), what
    assert sc.longest_false_m <= 2.0, what
