"""A campaign folder: what a field team (or ``railsight simulate``) brings home.

Layout (DESIGN.md): ``video.mp4`` or ``video/*.mp4``; ``gnss.nmea`` and/or
``gnss.gpx`` / ``gnss.csv`` (or the GoPro's own telemetry in the MP4);
``calibration/*.png|jpg`` with ``calibration/board.json``; ``gcps.csv``;
``survey.csv``; ``campaign.json`` (``crs``, ``lever_arm_m``,
``line_speed_kph``, ``gcp_targets``, ``notes``).  A simulated campaign adds
``truth/``, which nothing but ``evaluate`` may read.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from railsight.errors import FormatError, InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
GNSS_NAMES = ("gnss.nmea", "gnss.gpx", "gnss.csv")


@dataclass(frozen=True)
class CampaignFiles:
    """The files found in a campaign folder, and its ``campaign.json`` values."""

    root: Path
    videos: list[Path]
    gnss: list[Path]
    calibration_images: list[Path]
    board: dict[str, Any] | None
    gcps: Path | None
    gcp_list: Path | None
    survey: Path | None
    info: dict[str, Any] = field(default_factory=dict)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FormatError(f"{path}: not valid JSON (line {exc.lineno})", hint="fix the file") from None
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a JSON object")
    return data


def read_campaign(root: str | Path) -> CampaignFiles:
    """Find the inputs of a campaign folder.

    Raises
    ------
    InputError
        If the folder does not exist or holds no video.
    FormatError
        If ``campaign.json`` or ``calibration/board.json`` is malformed.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such campaign folder")
    videos = [root / "video.mp4"] if (root / "video.mp4").is_file() else []
    if (root / "video").is_dir():
        videos += sorted(p for p in (root / "video").iterdir() if p.suffix.lower() == ".mp4")
    if not videos:
        raise InputError(f"{root}: no video found", hint="put the video in video.mp4 or video/*.mp4")
    gnss = [root / name for name in GNSS_NAMES if (root / name).is_file()]
    calib_dir = root / "calibration"
    calibration_images: list[Path] = []
    board = None
    if calib_dir.is_dir():
        calibration_images = sorted(p for p in calib_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if (calib_dir / "board.json").is_file():
            board = _read_json(calib_dir / "board.json")
    info = _read_json(root / "campaign.json") if (root / "campaign.json").is_file() else {}

    def optional(name: str) -> Path | None:
        return root / name if (root / name).is_file() else None

    return CampaignFiles(
        root=root,
        videos=videos,
        gnss=gnss,
        calibration_images=calibration_images,
        board=board,
        gcps=optional("gcps.csv"),
        gcp_list=optional("gcp_list.txt"),
        survey=optional("survey.csv"),
        info=info,
    )
