"""Which chunk's measurement of a check point a project mapped in chunks keeps.

A check point in the overlap of two chunks is measured by both; the merge
counts it once, from the chunk whose core holds it (:func:`owning_chunk`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["owning_chunk"]


def owning_chunk(chunks: Sequence[int], inside: Sequence[bool], point: Any, cores: Sequence[Any]) -> int:
    """The position in ``chunks`` of the chunk whose measurement of a check point counts.

    The first chunk whose core covers the point; else the first that has the
    point beside its track (``inside``); else the first.

    Parameters
    ----------
    chunks
        Indices of the chunks that measured the point, in travel order.
    inside
        Per chunk, whether the train drove past the point in it.
    point
        The point's surveyed position (shapely ``Point``, project CRS), or None when unknown.
    cores
        The core polygons by chunk index (None: the chunk has none).
    """
    positions = range(len(chunks))
    owner = [k for k in positions if point is not None and cores[chunks[k]] is not None and cores[chunks[k]].covers(point)]
    beside = [k for k in positions if inside[k]]
    return (owner or beside or list(positions))[0]
