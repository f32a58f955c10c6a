"""What a format's ``read`` function returns for one work item: a :class:`Block` of
:class:`Piece` s (frames, cameras, language windows), handed from worker processes to the writer."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Piece:
    """Contiguous frames. ``new_episode`` ends the open episode (if any) and begins another."""

    frames: dict[str, np.ndarray]
    cameras: dict[str, Any]
    new_episode: bool = False
    source: str = ""
    scene: str = ""
    lang: list[tuple[int, int, str, str]] = field(default_factory=list)
    """Windows (start, end exclusive, ann, task) relative to this piece's first frame."""


@dataclass
class Block:
    pieces: list[Piece]
    end_episode: bool = True
    skipped: list[tuple[str, str]] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)


__all__ = ["Block", "Piece"]
