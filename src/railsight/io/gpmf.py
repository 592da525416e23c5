"""GoPro GPMF telemetry: KLV parser, GPS extraction, and the MP4 ``gpmd`` track.

GPMF (GoPro Metadata Format) is a tree of KLV items.  Each item is an 8-byte
header followed by its payload padded to a multiple of 4 bytes::

    key     4 bytes  FourCC, 7-bit ASCII (``DEVC``, ``STRM``, ``GPS5`` ...)
    type    1 byte   value type (``0`` = nested container of KLV items)
    size    1 byte   size of one structure (sample) in bytes
    repeat  2 bytes  big-endian number of structures

so the payload holds ``size * repeat`` bytes.  Values are big-endian.  A device
(``DEVC``) holds streams (``STRM``); inside a stream, "sticky" properties such as
``SCAL`` (divisor, one value or one per element), ``TYPE`` (element types of a
complex ``?`` structure), ``UNIT``/``SIUN`` and ``STNM`` come before the data
item they describe (e.g. ``GPS5``).

Layers of this module, lowest first:

* :func:`parse_gpmf` / :func:`decode_value` / :func:`encode_klv` — the format.
  Malformed input raises :class:`~railsight.errors.FormatError` and nothing
  else; recursion depth is bounded and no allocation exceeds the input size.
* :func:`extract_gps` — the GPS stream(s) of one payload (``GPS5``, or
  ``GPS9`` from HERO11 on), scaled, with ``GPSF``/``GPSP``/``GPSU``.
* :func:`iter_gpmd_packets` — the samples of an MP4's ``gpmd`` track with
  their presentation times (PyAV demuxes the data stream; a small ISO-BMFF
  walk of ``moov`` identifies which track is ``gpmd``).
* :func:`read_gopro_gps` — all of it: a :class:`GoProGps` record of numpy
  arrays, filtered for fix quality, with :class:`GpsStats`.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from railsight.errors import FormatError, InputError

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Numeric GPMF types: type char -> big-endian numpy dtype.  ``q``/``Q`` are
#: Q15.16 and Q31.32 fixed point, stored as signed integers.
NUMERIC_TYPES: dict[str, str] = {
    "b": ">i1",
    "B": ">u1",
    "s": ">i2",
    "S": ">u2",
    "l": ">i4",
    "L": ">u4",
    "f": ">f4",
    "d": ">f8",
    "j": ">i8",
    "J": ">u8",
    "q": ">i4",
    "Q": ">i8",
}
#: Byte-string types inside a complex structure: type char -> item size.
_BYTES_TYPES: dict[str, int] = {"c": 1, "F": 4, "G": 16, "U": 16}
_FIXED_POINT: dict[str, float] = {"q": 2.0**16, "Q": 2.0**32}

#: Deepest nesting accepted (real files use 2: DEVC > STRM).
MAX_DEPTH = 8
#: Longest expanded ``TYPE`` string accepted (a structure is at most 255 bytes).
_MAX_TYPE_LEN = 255

GPS_KEYS = ("GPS5", "GPS9")


# ---------------------------------------------------------------------------
# KLV format
# ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class KLV:
    """One GPMF item.

    Attributes
    ----------
    key
        FourCC, e.g. ``"GPS5"``.
    type
        Type character (``"l"``, ``"c"``, ``"?"`` ...); ``""`` for a nested
        container.
    struct_size
        Bytes per structure (sample).
    repeat
        Number of structures.
    payload
        The ``struct_size * repeat`` payload bytes, without padding.
    children
        Items of a nested container (empty for a leaf).
    offset
        Byte offset of the item's header in the parsed buffer.
    """

    key: str
    type: str
    struct_size: int
    repeat: int
    payload: bytes = field(repr=False)
    children: tuple[KLV, ...] = ()
    offset: int = 0

    @property
    def nested(self) -> bool:
        """True for a container of KLV items (type 0)."""
        return self.type == ""

    def find(self, key: str) -> KLV | None:
        """Return the first direct child with ``key``, or None."""
        for child in self.children:
            if child.key == key:
                return child
        return None

    def find_all(self, key: str) -> list[KLV]:
        """Return all direct children with ``key``, in order."""
        return [child for child in self.children if child.key == key]


def parse_gpmf(data: bytes | bytearray | memoryview, *, max_depth: int = MAX_DEPTH) -> tuple[KLV, ...]:
    """Parse a GPMF payload into a tree of :class:`KLV` items.

    Structure is checked, values are not decoded (see :func:`decode_value`).
    Trailing zero bytes are accepted as padding.  An item of an unknown but
    printable type is kept as a leaf so that newer cameras still parse.

    Parameters
    ----------
    data
        The payload, e.g. one sample of an MP4 ``gpmd`` track.
    max_depth
        Deepest nesting accepted.

    Returns
    -------
    tuple of KLV
        The top-level items (normally ``DEVC`` containers).

    Raises
    ------
    FormatError
        The payload is truncated or garbled.
    """
    buf = bytes(data)
    return _parse_level(buf, 0, len(buf), 0, max_depth)


def _parse_level(buf: bytes, start: int, end: int, depth: int, max_depth: int) -> tuple[KLV, ...]:
    items: list[KLV] = []
    pos = start
    while pos < end:
        if end - pos < 8 or buf[pos : pos + 8] == b"\0" * 8:
            # Zero padding may close a payload or a container; anything else is truncation.
            if not any(buf[pos:end]):
                break
            raise FormatError(f"truncated GPMF item header at byte {pos}")
        key_bytes = buf[pos : pos + 4]
        if not all(0x20 <= c < 0x7F for c in key_bytes):
            raise FormatError(f"invalid GPMF key {key_bytes!r} at byte {pos}")
        key = key_bytes.decode("ascii")
        type_byte, struct_size = buf[pos + 4], buf[pos + 5]
        repeat = int.from_bytes(buf[pos + 6 : pos + 8], "big")
        length = struct_size * repeat
        body = pos + 8
        if body + length > end:
            raise FormatError(
                f"GPMF item {key!r} at byte {pos} claims {length} bytes but only {end - body} remain"
            )
        payload = buf[body : body + length]
        if type_byte == 0:
            if depth + 1 > max_depth:
                raise FormatError(f"GPMF nesting deeper than {max_depth} at {key!r}, byte {pos}")
            children = _parse_level(buf, body, body + length, depth + 1, max_depth)
            items.append(KLV(key, "", struct_size, repeat, payload, children, pos))
        else:
            if not 0x20 < type_byte < 0x7F:
                raise FormatError(f"invalid GPMF type byte {type_byte:#04x} in {key!r} at byte {pos}")
            items.append(KLV(key, chr(type_byte), struct_size, repeat, payload, (), pos))
        # The padding of the very last item may be cut off by the container end.
        pos = body + ((length + 3) & ~3)
    return tuple(items)


def expand_type_spec(spec: str) -> str:
    """Expand a ``TYPE`` string's ``x[n]`` repeats: ``"f[3]L"`` -> ``"fffL"``.

    Raises
    ------
    FormatError
        Unknown element type or malformed repeat.
    """
    out: list[str] = []
    i = 0
    spec = spec.rstrip("\0")
    while i < len(spec):
        ch = spec[i]
        if ch not in NUMERIC_TYPES and ch not in _BYTES_TYPES:
            raise FormatError(f"GPMF TYPE {spec!r} has unsupported element type {ch!r}")
        i += 1
        count = 1
        if i < len(spec) and spec[i] == "[":
            m = re.match(r"\[(\d{1,3})\]", spec[i:])
            if not m:
                raise FormatError(f"GPMF TYPE {spec!r} has a malformed repeat at {i}")
            count = int(m.group(1))
            i += m.end()
        out.append(ch * count)
        if sum(map(len, out)) > _MAX_TYPE_LEN:
            raise FormatError(f"GPMF TYPE {spec[:40]!r} is longer than {_MAX_TYPE_LEN} elements")
    return "".join(out)


def _complex_dtype(spec: str) -> np.dtype[Any]:
    fields = []
    for n, ch in enumerate(expand_type_spec(spec)):
        fmt = NUMERIC_TYPES.get(ch) or f"S{_BYTES_TYPES[ch]}"
        fields.append((f"f{n}", fmt))
    if not fields:
        raise FormatError("GPMF TYPE is empty")
    return np.dtype(fields)


def decode_value(item: KLV, type_spec: str | None = None) -> NDArray[Any] | list[str]:
    """Decode a leaf item's payload.

    Parameters
    ----------
    item
        A leaf :class:`KLV`.
    type_spec
        The stream's sticky ``TYPE`` string, needed for complex (``?``) items.

    Returns
    -------
    numpy.ndarray or list of str
        Numeric types: array of shape ``(repeat, elements)`` in native byte
        order (``q``/``Q`` fixed point as float64).  Complex: structured array
        of shape ``(repeat,)`` with fields ``f0, f1 ...``.  ``c`` (one string if
        ``struct_size`` is 1, else one per structure), ``U`` (UTC
        ``yymmddhhmmss.sss``), ``F`` (FourCC), ``G`` (hex GUID): list of str.

    Raises
    ------
    FormatError
        The payload does not fit the type, or the type is unknown.
    """
    t, size, data = item.type, item.struct_size, item.payload
    if item.nested:
        raise FormatError(f"GPMF item {item.key!r} is a container and has no value")
    if t in NUMERIC_TYPES:
        dtype = np.dtype(NUMERIC_TYPES[t])
        if size % dtype.itemsize:
            raise FormatError(
                f"GPMF item {item.key!r}: structure size {size} is not a multiple of type {t!r} ({dtype.itemsize} bytes)"
            )
        arr = np.frombuffer(data, dtype=dtype).reshape(item.repeat, size // dtype.itemsize)
        if t in _FIXED_POINT:
            return arr.astype(np.float64) / _FIXED_POINT[t]
        return arr.astype(dtype.newbyteorder("="))
    if t == "c":
        text = data.decode("latin-1")  # GoPro writes e.g. "m/s²" with latin-1 ²
        if size <= 1:
            return [text.rstrip("\0")]
        return [text[i : i + size].rstrip("\0") for i in range(0, len(text), size)]
    if t in ("U", "F", "G"):
        width = _BYTES_TYPES[t]
        if size % width:
            raise FormatError(f"GPMF item {item.key!r}: structure size {size} does not fit type {t!r}")
        chunks = [data[i : i + width] for i in range(0, len(data), width)]
        if t == "G":
            return [c.hex() for c in chunks]
        return [c.decode("latin-1").rstrip("\0") for c in chunks]
    if t == "?":
        if not type_spec:
            raise FormatError(f"GPMF complex item {item.key!r} has no TYPE in its stream")
        dtype = _complex_dtype(type_spec)
        if dtype.itemsize != size:
            raise FormatError(
                f"GPMF item {item.key!r}: TYPE {type_spec!r} is {dtype.itemsize} bytes, structure is {size}"
            )
        return np.frombuffer(data, dtype=dtype)
    raise FormatError(f"GPMF item {item.key!r} has unsupported type {t!r}")


def decode_numeric(item: KLV, type_spec: str | None = None) -> FloatArray:
    """Decode a numeric or complex item as float64 of shape ``(repeat, elements)``.

    Raises
    ------
    FormatError
        The item holds text, or does not decode.
    """
    value = decode_value(item, type_spec)
    if isinstance(value, list):
        raise FormatError(f"GPMF item {item.key!r} holds text, expected numbers")
    if value.dtype.names:
        names = value.dtype.names
        if any(value.dtype[n].kind == "S" for n in names):
            raise FormatError(f"GPMF item {item.key!r}: TYPE {type_spec!r} has text elements")
        return np.stack([value[n].astype(np.float64) for n in names], axis=1).reshape(len(value), len(names))
    return value.astype(np.float64)


def iter_decoded(
    items: Sequence[KLV], _path: tuple[str, ...] = ()
) -> Iterator[tuple[tuple[str, ...], KLV, NDArray[Any] | list[str]]]:
    """Yield ``(path, item, value)`` for every leaf, applying each container's sticky ``TYPE``.

    Raises
    ------
    FormatError
        A leaf does not decode.
    """
    type_spec: str | None = None
    for item in items:
        path = (*_path, item.key)
        if item.nested:
            yield from iter_decoded(item.children, path)
            continue
        value = decode_value(item, type_spec)
        if item.key == "TYPE" and isinstance(value, list):
            type_spec = value[0] if value else None
        yield path, item, value


def encode_klv(
    key: str,
    type_char: str,
    values: ArrayLike | str | Sequence[str] | bytes,
    *,
    struct_size: int | None = None,
    type_spec: str | None = None,
) -> bytes:
    """Encode one leaf KLV item (header, payload, padding).

    The inverse of :func:`parse_gpmf` + :func:`decode_value`, for tests and the
    simulator.

    Parameters
    ----------
    key
        FourCC.
    type_char
        GPMF type character.
    values
        Numeric types: scalar -> one structure; 1-D -> one element per
        structure (as GoPro writes ``SCAL``); 2-D ``(n, k)`` -> ``n``
        structures of ``k`` elements.  ``q``/``Q`` take real numbers.  ``c``:
        a str (written as ``len`` structures of 1 char, as GoPro writes
        ``STNM``) or a list of str (one structure each, NUL-padded to the
        longest).  ``U``/``F``: str or list
        of str.  ``?``: 2-D numbers, with ``type_spec``.  ``bytes``: raw
        payload, with ``struct_size``.
    struct_size
        Override of the structure size (raw payloads).
    type_spec
        Element types of a complex ``?`` structure (its ``TYPE``).

    Returns
    -------
    bytes
        The item, padded to 4 bytes.

    Raises
    ------
    ValueError
        The values do not fit a KLV item (a programming error, not user input).
    """
    if len(key) != 4 or not key.isascii():
        raise ValueError(f"GPMF key must be 4 ASCII characters, got {key!r}")
    if len(type_char) != 1:
        raise ValueError(f"GPMF type must be one character, got {type_char!r}")
    if isinstance(values, (bytes, bytearray)):
        payload = bytes(values)
        size = struct_size if struct_size is not None else 1
    elif type_char in ("c", "U", "F"):
        width = {"c": 0, "U": 16, "F": 4}[type_char]
        if isinstance(values, str) and type_char == "c":
            payload, size = values.encode("latin-1"), 1
        else:
            # c, U and F take a str or a list of str (see ``values``): narrow the ArrayLike union to that.
            strings: list[str] = [values] if isinstance(values, str) else list(cast(Sequence[str], values))
            size = width or max((len(s) for s in strings), default=0)
            payload = b"".join(s.encode("latin-1").ljust(size, b"\0")[:size] for s in strings)
    elif type_char == "?":
        if not type_spec:
            raise ValueError("complex GPMF items need type_spec")
        dtype = _complex_dtype(type_spec)
        rows = np.atleast_2d(np.asarray(values))
        arr = np.zeros(len(rows), dtype=dtype)
        for n, name in enumerate(dtype.names or ()):
            arr[name] = rows[:, n]
        payload, size = arr.tobytes(), dtype.itemsize
    elif type_char in NUMERIC_TYPES:
        dtype = np.dtype(NUMERIC_TYPES[type_char])
        arr = np.asarray(values, dtype=np.float64 if type_char in _FIXED_POINT else None)
        if arr.ndim == 0:
            arr = arr.reshape(1, 1)
        elif arr.ndim == 1:
            arr = arr.reshape(-1, 1)
        elif arr.ndim != 2:
            raise ValueError(f"GPMF values must be at most 2-D, got shape {arr.shape}")
        if type_char in _FIXED_POINT:
            arr = np.round(arr * _FIXED_POINT[type_char])
        payload, size = arr.astype(dtype).tobytes(), arr.shape[1] * dtype.itemsize
    else:
        raise ValueError(f"cannot encode GPMF type {type_char!r} from {type(values).__name__}")
    if struct_size is not None:
        size = struct_size
    if size == 0:
        repeat = 0
    else:
        if len(payload) % size:
            raise ValueError(f"payload of {len(payload)} bytes is not a whole number of {size}-byte structures")
        repeat = len(payload) // size
    if not (0 <= size <= 255 and repeat <= 0xFFFF):
        raise ValueError(f"GPMF item {key!r} too large: size {size}, repeat {repeat}")
    header = key.encode("ascii") + bytes([ord(type_char), size]) + repeat.to_bytes(2, "big")
    return header + payload + b"\0" * (-len(payload) % 4)


def encode_container(key: str, children: Iterable[bytes]) -> bytes:
    """Encode a nested container (``DEVC``, ``STRM``) around encoded items.

    Raises
    ------
    ValueError
        The children exceed the 65535-byte limit of a container.
    """
    body = b"".join(children)
    if len(body) > 0xFFFF:
        raise ValueError(f"GPMF container {key!r} of {len(body)} bytes exceeds 65535")
    return key.encode("ascii") + bytes([0, 1]) + len(body).to_bytes(2, "big") + body


def parse_gpsu(text: str) -> float:
    """Convert a GPMF UTC string ``yymmddhhmmss.sss`` to POSIX seconds.

    Raises
    ------
    FormatError
        Not a valid date and time.
    """
    m = re.fullmatch(r"(\d\d)(\d\d)(\d\d)(\d\d)(\d\d)(\d\d)(?:\.(\d{1,6}))?", text.strip().rstrip("\0"))
    if not m:
        raise FormatError(f"GPMF UTC time {text[:20]!r} is not yymmddhhmmss.sss")
    yy, mo, dd, hh, mi, ss = (int(g) for g in m.groups()[:6])
    frac = float("0." + m.group(7)) if m.group(7) else 0.0
    try:
        dt = datetime(2000 + yy, mo, dd, hh, mi, ss, tzinfo=UTC)
    except ValueError as exc:
        raise FormatError(f"GPMF UTC time {text[:20]!r} is not a valid date: {exc}") from None
    return dt.timestamp() + frac


# ---------------------------------------------------------------------------
# GPS streams of one payload
# ---------------------------------------------------------------------------

_GPS9_EPOCH = datetime(2000, 1, 1, tzinfo=UTC).timestamp()


@dataclass(frozen=True)
class GpsBlock:
    """The GPS samples of one stream of one payload, scaled to physical units.

    Attributes
    ----------
    kind
        ``"GPS5"`` or ``"GPS9"``.
    device
        ``DVNM`` of the device, or ``""``.
    values
        ``(n, 5)`` float64: latitude, longitude (degrees), altitude (m),
        2-D speed, 3-D speed (m/s).
    fix
        ``(n,)`` int: 0 none, 2 2-D, 3 3-D; -1 where the stream gave no
        ``GPSF``.
    precision
        ``(n,)`` float64: dilution of precision × 100 (``GPSP``); NaN where
        absent.
    utc
        ``(n,)`` float64 POSIX seconds per sample (``GPS9`` only; NaN for
        ``GPS5``, whose time comes from :attr:`gpsu`).
    gpsu
        The stream's ``GPSU`` string, or None.
    altitude_ref
        The stream's ``GPSA`` (altitude reference, e.g. ``"MSLV"``), or None.
    """

    kind: str
    device: str
    values: FloatArray
    fix: NDArray[np.int16]
    precision: FloatArray
    utc: FloatArray
    gpsu: str | None
    altitude_ref: str | None = None


def _scale(raw: FloatArray, scal: KLV | None, key: str) -> FloatArray:
    if scal is None:
        return raw
    s = decode_numeric(scal).ravel()
    if s.size not in (1, raw.shape[1]):
        raise FormatError(f"GPMF SCAL of {key!r} has {s.size} values for {raw.shape[1]} elements")
    if np.any(s == 0) or not np.all(np.isfinite(s)):
        raise FormatError(f"GPMF SCAL of {key!r} contains zero or non-finite values")
    with np.errstate(all="ignore"):  # absurd scales give inf, which the sample filter drops
        return raw / s


def _first_string(item: KLV | None) -> str | None:
    if item is None:
        return None
    value = decode_value(item)
    if isinstance(value, list):
        return value[0] if value else None
    raise FormatError(f"GPMF item {item.key!r} should hold text")


def _first_number(item: KLV | None) -> float | None:
    if item is None:
        return None
    value = decode_numeric(item)
    return float(value.flat[0]) if value.size else None


def _fix_code(value: float | None) -> int:
    """A GPSF value as an int; -1 (unknown) when absent or garbled."""
    if value is None or not math.isfinite(value) or not 0 <= value <= 255:
        return -1
    return int(value)


def _stream_gps(strm: KLV, device: str) -> list[GpsBlock]:
    """GPS blocks of one STRM, applying the sticky properties before each."""
    blocks: list[GpsBlock] = []
    sticky: dict[str, KLV] = {}
    for item in strm.children:
        if item.key not in GPS_KEYS:
            sticky[item.key] = item
            continue
        scal, type_spec = sticky.get("SCAL"), _first_string(sticky.get("TYPE"))
        raw = decode_numeric(item, type_spec)
        n = raw.shape[0]
        if item.key == "GPS5":
            if raw.shape[1] != 5:
                raise FormatError(f"GPMF GPS5 has {raw.shape[1]} elements per sample, expected 5")
            values = _scale(raw, scal, item.key)
            fix_v = _first_number(sticky.get("GPSF"))
            prec_v = _first_number(sticky.get("GPSP"))
            fix = np.full(n, _fix_code(fix_v), dtype=np.int16)
            precision = np.full(n, np.nan if prec_v is None else prec_v)
            utc = np.full(n, np.nan)
        else:
            if raw.shape[1] != 9:
                raise FormatError(f"GPMF GPS9 has {raw.shape[1]} elements per sample, expected 9")
            all9 = _scale(raw, scal, item.key)
            values = all9[:, :5]
            # GPS9: days since 2000-01-01, seconds since midnight, DOP, fix per sample.
            with np.errstate(all="ignore"):
                utc = _GPS9_EPOCH + all9[:, 5] * 86400.0 + all9[:, 6]
            precision = all9[:, 7] * 100.0  # same unit as GPSP (DOP × 100)
            fix = np.array([_fix_code(v) for v in all9[:, 8]], dtype=np.int16)
        gpsu = _first_string(sticky.get("GPSU"))
        gpsa = sticky.get("GPSA")
        altitude_ref = _first_string(gpsa) if gpsa is not None and gpsa.type in ("c", "F", "U") else None
        blocks.append(GpsBlock(item.key, device, values, fix, precision, utc, gpsu, altitude_ref))
    return blocks


def extract_gps(payload: bytes | Sequence[KLV]) -> list[GpsBlock]:
    """Extract the GPS streams (``GPS5``, ``GPS9``) of one GPMF payload.

    Parameters
    ----------
    payload
        Raw payload bytes or already parsed top-level items.

    Returns
    -------
    list of GpsBlock
        In payload order; empty when the payload has no GPS stream.

    Raises
    ------
    FormatError
        The payload or its GPS stream is malformed.
    """
    items = parse_gpmf(payload) if isinstance(payload, (bytes, bytearray, memoryview)) else tuple(payload)
    blocks: list[GpsBlock] = []
    for devc in items:
        if not devc.nested:
            continue
        device = _first_string(devc.find("DVNM")) or ""
        for strm in devc.children:
            if strm.nested and any(c.key in GPS_KEYS for c in strm.children):
                blocks.extend(_stream_gps(strm, device))
    return blocks


# ---------------------------------------------------------------------------
# MP4 gpmd track
# ---------------------------------------------------------------------------

_MAX_MOOV = 512 * 1024 * 1024  # a moov larger than this is not a camera file


@dataclass(frozen=True)
class GpmdPacket:
    """One sample of the ``gpmd`` track: a GPMF payload and its time.

    Attributes
    ----------
    data
        The GPMF payload.
    start_s
        Presentation time in the video (seconds), from the track's ``stts``
        and timescale.
    duration_s
        The sample's duration (seconds), or None if the file gives none.
    """

    data: bytes = field(repr=False)
    start_s: float
    duration_s: float | None


def _boxes(buf: bytes, start: int, end: int) -> Iterator[tuple[bytes, int, int]]:
    """Yield ``(type, body_start, body_end)`` of the ISO-BMFF boxes in ``buf[start:end]``."""
    pos = start
    while pos + 8 <= end:
        size = int.from_bytes(buf[pos : pos + 4], "big")
        kind = buf[pos + 4 : pos + 8]
        head = 8
        if size == 1:
            if pos + 16 > end:
                raise FormatError(f"truncated 64-bit box header at byte {pos}")
            size, head = int.from_bytes(buf[pos + 8 : pos + 16], "big"), 16
        elif size == 0:
            size = end - pos
        if size < head or pos + size > end:
            raise FormatError(f"MP4 box {kind!r} at byte {pos} has impossible size {size}")
        yield kind, pos + head, pos + size
        pos += size


def _child(buf: bytes, start: int, end: int, kind: bytes) -> tuple[int, int] | None:
    for k, s, e in _boxes(buf, start, end):
        if k == kind:
            return s, e
    return None


def _read_moov(path: Path) -> bytes:
    """Read the ``moov`` box body, skipping other top-level boxes by seeking."""
    with path.open("rb") as f:
        f.seek(0, os.SEEK_END)
        file_size = f.tell()
        pos = 0
        while pos + 8 <= file_size:
            f.seek(pos)
            head = f.read(16)
            size, kind, hlen = int.from_bytes(head[:4], "big"), head[4:8], 8
            if size == 1 and len(head) == 16:
                size, hlen = int.from_bytes(head[8:16], "big"), 16
            elif size == 0:
                size = file_size - pos
            if size < hlen or pos + size > file_size:
                break  # a cut-off file: whatever follows cannot be trusted
            if kind == b"moov":
                if size > _MAX_MOOV:
                    raise FormatError(f"{path}: moov box of {size} bytes is implausibly large")
                f.seek(pos + hlen)
                return f.read(size - hlen)
            pos += size
    raise InputError(f"{path}: not an MP4 file, or its moov box is missing (a truncated recording?)")


def find_gpmd_tracks(path: str | os.PathLike[str]) -> list[int]:
    """Return the track IDs of the ``gpmd`` (GoPro telemetry) tracks of an MP4.

    A track is ``gpmd`` when its first ``stsd`` sample entry has that format
    (its ``hdlr`` is then ``meta``).  Only ``moov`` is read.

    Raises
    ------
    InputError
        The file is missing or not an MP4.
    FormatError
        The ``moov`` box is malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    moov = _read_moov(path)
    ids: list[int] = []
    for kind, s, e in _boxes(moov, 0, len(moov)):
        if kind != b"trak":
            continue
        tkhd, mdia = _child(moov, s, e, b"tkhd"), _child(moov, s, e, b"mdia")
        if tkhd is None or mdia is None:
            continue
        minf = _child(moov, *mdia, b"minf")
        stbl = _child(moov, *minf, b"stbl") if minf else None
        stsd = _child(moov, *stbl, b"stsd") if stbl else None
        if stsd is None or stsd[1] - stsd[0] < 16:
            continue
        fmt = moov[stsd[0] + 12 : stsd[0] + 16]  # version/flags, entry count, entry size, format
        if fmt != b"gpmd":
            continue
        version = moov[tkhd[0]]
        at = tkhd[0] + (20 if version == 1 else 12)  # after version/flags and the two times
        if at + 4 > tkhd[1]:
            raise FormatError(f"{path}: truncated tkhd box")
        ids.append(int.from_bytes(moov[at : at + 4], "big"))
    return ids


def iter_gpmd_packets(path: str | os.PathLike[str]) -> Iterator[GpmdPacket]:
    """Yield the samples of an MP4's first ``gpmd`` track with their times.

    PyAV demuxes the track (its stream id is the MP4 track ID); times are the
    samples' presentation times from the track's ``stts`` and timescale, on
    the same timeline as the video.

    Raises
    ------
    InputError
        No such file, not an MP4, or no ``gpmd`` track.
    FormatError
        The file cannot be demuxed.
    """
    import av  # heavy import: only when an MP4 is actually read

    path = Path(path)
    ids = find_gpmd_tracks(path)
    if not ids:
        raise InputError(
            f"{path}: no GoPro telemetry track (gpmd) in this MP4",
            hint="use an external GNSS log with --gnss",
        )
    try:
        # Camera metadata is not always UTF-8; a bad tag must not make the clip unreadable.
        container = av.open(str(path), metadata_errors="replace")
    except (av.FFmpegError, OSError, ValueError) as exc:  # UnicodeDecodeError is a ValueError
        raise FormatError(f"{path}: PyAV cannot open the file: {exc}") from None
    with container:
        streams = [s for s in container.streams if s.id == ids[0]]
        if not streams:
            raise FormatError(f"{path}: PyAV does not expose the gpmd track {ids[0]}")
        stream = streams[0]
        try:
            for pkt in container.demux(stream):
                if pkt.size == 0 or pkt.pts is None or pkt.time_base is None:
                    continue  # the demuxer's end-of-stream flush packet
                tb = pkt.time_base
                duration = float(pkt.duration * tb) if pkt.duration else None
                yield GpmdPacket(bytes(pkt), float(pkt.pts * tb), duration)
        except av.FFmpegError as exc:
            raise FormatError(f"{path}: cannot demux the gpmd track: {exc}") from None


# ---------------------------------------------------------------------------
# The whole file
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class GpsStats:
    """What :func:`read_gopro_gps` read and dropped.

    Attributes
    ----------
    source
        The file read.
    stream
        ``"GPS5"``, ``"GPS9"`` or ``"GPS5+GPS9"``.
    packets
        GPMF payloads read.
    bad_packets
        Payloads skipped because they were malformed.
    gps_packets
        Payloads holding GPS samples.
    samples
        GPS samples before filtering.
    dropped_invalid
        Samples dropped because lat/lon were non-finite, off the globe or
        exactly (0, 0) (what a camera writes before its first fix).
    dropped_fix
        Valid samples dropped because their fix was below ``min_fix``.
    dropped_precision
        Samples with a good fix dropped because ``precision > max_precision``.
    packets_without_utc
        GPS payloads whose UTC (``GPSU``) was missing or invalid (their
        samples have NaN ``utc``).
    min_fix, max_precision
        The thresholds used.
    precision_fallback
        True when every sample with a good fix failed ``max_precision``, so
        that they were all kept instead (a warning says so): a recording with
        a poor sky view still gives a track, and the caller decides.
    altitude_ref
        The first ``GPSA`` altitude reference seen (newer cameras), or None:
        then ``GPS5`` altitude is as GoPro documents it, WGS 84.
    """

    source: str
    stream: str
    packets: int
    bad_packets: int
    gps_packets: int
    samples: int
    dropped_invalid: int
    dropped_fix: int
    dropped_precision: int
    packets_without_utc: int
    min_fix: int
    max_precision: float
    altitude_ref: str | None = None
    precision_fallback: bool = False

    @property
    def dropped(self) -> int:
        """Samples dropped in all."""
        return self.dropped_invalid + self.dropped_fix + self.dropped_precision

    @property
    def kept(self) -> int:
        """Samples kept."""
        return self.samples - self.dropped


@dataclass(frozen=True)
class GoProGps:
    """GPS samples of a GoPro recording, one element per sample, in time order.

    Attributes
    ----------
    utc
        POSIX seconds (float64).  ``GPS5``: the packet's ``GPSU`` plus the
        sample's offset in video time from the packet start (GPSU is taken
        as the time of the packet's first sample); ``GPS9``: the sample's own
        time.  NaN where the packet had no valid UTC.
    video_time_s
        Time in the video (seconds).  The n samples of a packet are spread
        linearly over ``[start, next packet's start)``, i.e. sample ``i`` at
        ``start + i/n * (next_start - start)``; the last packet ends at its
        own ``stts`` duration.
    lat, lon
        WGS 84 degrees.
    alt
        Metres, as the camera reports it; not converted.  GoPro's GPMF
        documentation gives ``GPS5`` altitude as WGS 84 (ellipsoidal
        height), though some firmware is reported to write height above
        mean sea level, and newer cameras may name the reference in a
        ``GPSA`` key (see :attr:`GpsStats.altitude_ref`).  The real test
        clips read about -20 m on the Californian coast, where the geoid is
        about -35 m: ellipsoidal height, as documented.
    speed2d, speed3d
        Ground and 3-D speed, m/s.
    fix
        0 none, 2 2-D, 3 3-D (-1 if the stream gave no ``GPSF``).
    precision
        ``GPSP``: dilution of precision × 100 (under 500 is good); NaN if
        absent.
    stats
        Counts of what was read and dropped.
    """

    utc: FloatArray
    video_time_s: FloatArray
    lat: FloatArray
    lon: FloatArray
    alt: FloatArray
    speed2d: FloatArray
    speed3d: FloatArray
    fix: NDArray[np.int16]
    precision: FloatArray
    stats: GpsStats

    def __post_init__(self) -> None:
        n = len(self.utc)
        for name in ("video_time_s", "lat", "lon", "alt", "speed2d", "speed3d", "fix", "precision"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"GoProGps.{name} has {len(getattr(self, name))} samples, utc has {n}")

    def __len__(self) -> int:
        return len(self.utc)


def _last_end(pkts: Sequence[GpmdPacket]) -> float:
    """End of the last packet: its own duration, else the span of the one before, else 1 s."""
    last = pkts[-1]
    if last.duration_s and last.duration_s > 0:
        return last.start_s + last.duration_s
    if len(pkts) > 1:  # GoPro writes packets of ~1 s, so the previous span is a good guess
        return last.start_s + (last.start_s - pkts[-2].start_s)
    return last.start_s + 1.0


def gps_from_packets(
    packets: Iterable[GpmdPacket],
    *,
    source: str = "<packets>",
    min_fix: int = 3,
    max_precision: float = 500.0,
    strict: bool = False,
) -> GoProGps:
    """Assemble timed GPMF payloads into a filtered :class:`GoProGps`.

    Parameters
    ----------
    packets
        Payloads with their start times (sorted here by start time).  The
        ``n`` samples of a packet are spread linearly from its start to the
        next packet's start; the last packet ends after its own duration.
    source
        Name of the file, for messages and stats.
    min_fix
        Samples with ``fix < min_fix`` are dropped (3 keeps 3-D fixes only;
        0 keeps everything).
    max_precision
        Samples with ``precision`` (DOP × 100) above this are dropped; NaN
        precision is kept.  ``inf`` disables the test.  When it would drop
        every sample that has a good fix, all of them are kept instead, with
        a warning (:attr:`GpsStats.precision_fallback`).
    strict
        Raise on the first malformed payload instead of skipping it.

    Raises
    ------
    InputError
        No payload holds a GPS stream (GPS off, or a camera without GPS).
    FormatError
        All payloads are malformed, or one is and ``strict`` is set.
    """
    pkts = sorted(packets, key=lambda p: p.start_s)  # stable: file order where times tie
    # A packet ends where the next one (any, even a malformed one) starts.
    ends = ([p.start_s for p in pkts[1:]] + [_last_end(pkts)]) if pkts else []
    per_packet: list[tuple[GpmdPacket, float, list[GpsBlock]]] = []
    bad = 0
    for k, pkt in enumerate(pkts):
        try:
            blocks = extract_gps(pkt.data)
        except FormatError as exc:
            if strict:
                raise FormatError(f"{source}: telemetry packet {k} at {pkt.start_s:.3f} s: {exc.message}") from None
            log.warning("%s: skipping malformed telemetry packet %d at %.3f s: %s", source, k, pkt.start_s, exc)
            bad += 1
            continue
        # Prefer GPS5 where a payload has both (HERO11/12 write both, same fixes).
        gps5 = [b for b in blocks if b.kind == "GPS5"]
        per_packet.append((pkt, ends[k], gps5 or blocks))
    if pkts and bad == len(pkts):
        raise FormatError(f"{source}: all {bad} telemetry packets are malformed")
    if not any(blocks for _, _, blocks in per_packet):
        raise InputError(
            f"{source}: GoPro telemetry has no GPS5/GPS9 stream (GPS off or no GPS in this camera)",
            hint="use an external GNSS log with --gnss",
        )

    cols: dict[str, list[NDArray[Any]]] = {k: [] for k in ("utc", "t", "values", "fix", "precision")}
    kinds: set[str] = set()
    no_utc = 0
    for pkt, end, blocks in per_packet:
        if not blocks:
            continue
        values = np.concatenate([b.values for b in blocks])
        n = len(values)
        t = pkt.start_s + np.arange(n) / max(n, 1) * (end - pkt.start_s)
        utc = np.concatenate([b.utc for b in blocks])
        if any(b.kind == "GPS5" for b in blocks):
            gpsu = next((b.gpsu for b in blocks if b.gpsu), None)
            try:
                base = parse_gpsu(gpsu) if gpsu else math.nan
            except FormatError:
                base = math.nan
            if math.isnan(base):
                no_utc += 1
            utc = base + (t - pkt.start_s)
        kinds.update(b.kind for b in blocks)
        cols["utc"].append(utc)
        cols["t"].append(t)
        cols["values"].append(values)
        cols["fix"].append(np.concatenate([b.fix for b in blocks]))
        cols["precision"].append(np.concatenate([b.precision for b in blocks]))

    values = np.concatenate(cols["values"]).reshape(-1, 5)
    fix = np.concatenate(cols["fix"]).astype(np.int16)
    precision = np.concatenate(cols["precision"]).astype(np.float64)
    lat, lon = values[:, 0], values[:, 1]
    # Garbled or pre-fix samples: non-finite, off the globe, or exactly (0, 0).
    valid = (
        np.isfinite(values).all(axis=1)
        & (np.abs(lat) <= 90.0)
        & (np.abs(lon) <= 180.0)
        & ~((lat == 0.0) & (lon == 0.0))
    )
    fix_ok = valid & (fix >= min_fix)
    prec_ok = ~(precision > max_precision)  # NaN precision is not evidence of a bad fix
    keep = fix_ok & prec_ok
    # Every good-fix sample imprecise: keep them (with a warning) rather than lose the whole track.
    fallback = bool(fix_ok.any() and not keep.any())
    if fallback:
        prec_ok = np.ones_like(prec_ok)
        keep = fix_ok.copy()
        finite = precision[fix_ok][np.isfinite(precision[fix_ok])]
        log.warning(
            "%s: all %d GPS samples with a fix have a precision (GPSP, DOP x 100) above %g (best %g); "
            "using them all (raise ingest.gopro_max_precision to silence this, or give a better GNSS log)",
            source, int(fix_ok.sum()), max_precision, float(finite.min()) if finite.size else float("nan"),
        )
    stats = GpsStats(
        source=source,
        stream="+".join(sorted(kinds)),
        packets=len(pkts),
        bad_packets=bad,
        gps_packets=sum(1 for _, _, b in per_packet if b),
        samples=len(values),
        dropped_invalid=int(np.count_nonzero(~valid)),
        dropped_fix=int(np.count_nonzero(valid & ~fix_ok)),
        dropped_precision=int(np.count_nonzero(fix_ok & ~prec_ok)),
        packets_without_utc=no_utc,
        min_fix=min_fix,
        max_precision=max_precision,
        altitude_ref=next((b.altitude_ref for _, _, bl in per_packet for b in bl if b.altitude_ref), None),
        precision_fallback=fallback,
    )
    if stats.dropped:
        log.info(
            "%s: dropped %d of %d GPS samples (%d invalid, %d fix < %d, %d precision > %g)",
            source,
            stats.dropped,
            stats.samples,
            stats.dropped_invalid,
            stats.dropped_fix,
            min_fix,
            stats.dropped_precision,
            max_precision,
        )
    kept = values[keep]
    return GoProGps(
        utc=np.concatenate(cols["utc"]).astype(np.float64)[keep],
        video_time_s=np.concatenate(cols["t"]).astype(np.float64)[keep],
        lat=kept[:, 0].copy(),
        lon=kept[:, 1].copy(),
        alt=kept[:, 2].copy(),
        speed2d=kept[:, 3].copy(),
        speed3d=kept[:, 4].copy(),
        fix=fix[keep],
        precision=precision[keep],
        stats=stats,
    )


def read_gopro_gps(
    path: str | os.PathLike[str],
    *,
    min_fix: int = 3,
    max_precision: float = 500.0,
    strict: bool = False,
) -> GoProGps:
    """Read the GPS telemetry of a GoPro MP4 (or of a raw GPMF payload file).

    Parameters
    ----------
    path
        A GoPro ``.mp4`` with a ``gpmd`` track, or a ``.raw``/``.gpmf`` file
        holding one raw GPMF payload (taken to start at 0 s and last 1 s).
    min_fix, max_precision, strict
        See :func:`gps_from_packets`.

    Returns
    -------
    GoProGps
        The kept samples and the stats of what was dropped.

    Raises
    ------
    InputError
        Missing file, no telemetry track, or no GPS stream in it.
    FormatError
        Malformed file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.suffix.lower() in (".raw", ".gpmf", ".bin"):
        packets: Iterable[GpmdPacket] = [GpmdPacket(path.read_bytes(), 0.0, 1.0)]
    else:
        packets = iter_gpmd_packets(path)
    return gps_from_packets(
        packets, source=str(path), min_fix=min_fix, max_precision=max_precision, strict=strict
    )
