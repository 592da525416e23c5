"""Shared hypothesis helpers for the readers' fuzz tests: byte-level mutations of a valid file."""

from __future__ import annotations

from hypothesis import strategies as st

Edit = tuple[int, str, int]


def byte_edits(valid: bytes, max_size: int = 6) -> st.SearchStrategy[list[Edit]]:
    """Lists of (position, "del" | "ins" | "rep", byte) edits within ``valid``."""
    return st.lists(
        st.tuples(st.integers(0, len(valid) - 1), st.sampled_from(["del", "ins", "rep"]), st.integers(0, 255)),
        min_size=1,
        max_size=max_size,
    )


def apply_edits(valid: bytes, edits: list[Edit]) -> bytes:
    """Apply ``edits`` (from :func:`byte_edits`) to a copy of ``valid``."""
    b = bytearray(valid)
    for pos, op, val in edits:
        pos = min(pos, len(b) - 1)
        if op == "del" and len(b) > 1:
            del b[pos]
        elif op == "ins":
            b.insert(pos, val)
        else:
            b[pos] = val
    return bytes(b)
