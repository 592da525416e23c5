"""What the ``chunks`` stage leaves for the merges: ``chunks/plan.json``, ``cores.gpkg``, ``summary.json``.

:func:`read_chunked_run` gathers them into a :class:`ChunkedRun`, the value
the pipeline hands to a stage's ``merge`` hook in a project mapped in chunks.
The writer is :mod:`railsight.chunked`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from railsight.errors import ProjectError

__all__ = [
    "CHUNK_JSON",
    "CORES",
    "PLAN",
    "SUMMARY",
    "ChunkResult",
    "ChunkStatus",
    "ChunkedRun",
    "read_chunk_results",
    "read_chunked_run",
    "read_cores",
]

#: Project-relative paths of the chunks stage's files.
PLAN = "chunks/plan.json"
CORES = "chunks/cores.gpkg"
SUMMARY = "chunks/summary.json"
#: What marks a chunk project (the chunk's place in its campaign), chunk-relative.
CHUNK_JSON = "chunk.json"

ChunkStatus = Literal["done", "failed", "not_mapped"]


@dataclass(frozen=True)
class ChunkResult:
    """A mapped chunk as the merging stages see it."""

    index: int
    name: str
    root: Path
    status: ChunkStatus
    message: str


@dataclass(frozen=True)
class ChunkedRun:
    """A project's chunks as the merges read them.

    Attributes
    ----------
    chunks
        Every chunk of ``summary.json``, in travel order.
    cores
        Per chunk its core polygon (shapely, project CRS), None for a chunk without positions.
    path_xy
        ``(n, 2)`` camera path ``(e, n)`` the chainage runs along.
    """

    chunks: list[ChunkResult]
    cores: list[Any]
    path_xy: NDArray[np.float64]

    @property
    def done(self) -> list[ChunkResult]:
        """The chunks that were mapped."""
        return [r for r in self.chunks if r.status == "done"]


def read_chunk_results(root: Path) -> list[ChunkResult]:
    """The chunks of ``chunks/summary.json`` of the project at ``root`` in order (empty when the stage has not run)."""
    path = root / SUMMARY
    if not path.is_file():
        return []
    data = json.loads(path.read_text(encoding="utf-8"))
    return [
        ChunkResult(int(c["index"]), str(c["name"]), root / "chunks" / str(c["name"]), c["status"], str(c.get("message", "")))
        for c in data["chunks"]
    ]


def read_cores(root: Path, crs: str) -> tuple[list[Any], NDArray[np.float64]]:
    """The chunk cores (shapely polygons, in chunk order, None for unmapped chunks) and the camera path.

    Raises
    ------
    ProjectError
        The chunks stage has not written ``cores.gpkg``.
    """
    from railsight.io.layers import read_layer

    path = root / CORES
    if not path.is_file():
        raise ProjectError(f"{path}: missing", hint=f"run 'railsight chunks {root}'")
    layer = read_layer(path, "cores", crs)
    plan = json.loads((root / PLAN).read_text(encoding="utf-8"))
    cores: list[Any] = [None] * len(plan["chunks"])
    for geom, idx in zip(layer.geometries, np.asarray(layer.attributes["chunk"]).tolist(), strict=True):
        cores[int(idx)] = geom
    line = read_layer(path, "path", crs).geometries[0]
    return cores, np.asarray(line.coords, dtype=np.float64)[:, :2]


def read_chunked_run(root: Path, crs: str) -> ChunkedRun:
    """The cores, camera path and chunk outcomes the chunks stage wrote for the project at ``root``.

    Raises
    ------
    ProjectError
        The chunks stage has not written ``cores.gpkg``.
    """
    cores, path_xy = read_cores(root, crs)
    return ChunkedRun(read_chunk_results(root), cores, path_xy)
