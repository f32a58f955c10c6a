"""Planner clips past their language window: the next subtask (extend) or the subtask held done (hold)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.errors import ConfigError
from gevrm_cli.train.clips import ClipsConfig, VideoClips


@pytest.fixture(scope="module")
def two_windows(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One 40-frame episode, frame t filled with the value t; windows [0, 15) and [15, 40)."""
    from gevrm_cli.data.ingest.calvin import ACTION_SPACE

    path = tmp_path_factory.mktemp("clips") / "two.h5"
    w = DatasetWriter(path, source_format="calvin", fps=30, codec="none", action_space=ACTION_SPACE)
    frames = np.repeat(np.arange(40, dtype=np.uint8)[:, None, None, None], 16, 1).repeat(16, 2).repeat(3, 3)
    w.add_episode(
        {"rel_actions": np.zeros((40, 7), np.float32)}, {"rgb_static": frames}, source="e", scene="A"
    )
    w.add_lang(episode=0, start=0, end=15, ann="open the drawer", task="open_drawer")
    w.add_lang(episode=0, start=15, end=40, ann="turn on the light", task="turn_on_lightbulb")
    return w.finalize()


def _rows(clips: VideoClips, i: int) -> list[int]:
    video = clips[i]["video"]  # (3, T, S, S) in [-1, 1]
    return [round(float(v)) for v in (video[0, :, 0, 0] + 1) * 127.5]


def test_held_clips_repeat_the_windows_last_frame_and_start_anywhere_in_it(two_windows: Path) -> None:
    base = dict(frames=5, frame_interval=4, stride=1, size=16)
    extend = VideoClips(two_windows, ClipsConfig(**base))  # type: ignore[arg-type]
    hold = VideoClips(two_windows, ClipsConfig(**base, hold_past_window=True))  # type: ignore[arg-type]
    # extend: a clip (17 rows) must fit the episode, so window 2 starts at 15..23 only
    assert extend.starts.tolist() == list(range(0, 15)) + list(range(15, 24))
    assert hold.starts.tolist() == list(range(0, 40))
    i = extend.starts.tolist().index(10)
    assert _rows(extend, i) == [10, 14, 18, 22, 26]  # runs on into the next subtask's frames
    assert extend[i]["text"] == "open the drawer"
    assert _rows(hold, 10) == [10, 14, 14, 14, 14]  # the subtask held at its last frame (row 14)
    assert _rows(hold, 30) == [30, 34, 38, 39, 39]
    assert _rows(hold, 15) == [15, 19, 23, 27, 31]  # a clip inside its window is unchanged
    assert hold[10]["text"] == "open the drawer" and hold[15]["text"] == "turn on the light"


def test_holding_needs_language_windows() -> None:
    with pytest.raises(ConfigError, match="source=lang"):
        ClipsConfig(source="episodes", hold_past_window=True)


def test_rows_name_the_frames_a_clip_shows_and_read_rows_reads_them(two_windows: Path) -> None:
    hold = VideoClips(two_windows, ClipsConfig(frames=5, frame_interval=4, stride=1, size=16, hold_past_window=True))  # type: ignore[arg-type]  # fmt: skip
    for i in (0, 10, 15, 30):
        assert hold.rows(i).tolist() == _rows(hold, i)
    rows = np.array([3, 4, 20, 39])  # two reads: rows 3-4 and 20..39 are more than 16 rows apart
    frames = hold.read_rows(rows)
    assert frames.shape == (4, 3, 16, 16)
    assert [round(float(v)) for v in (frames[:, 0, 0, 0] + 1) * 127.5] == rows.tolist()
    torch.testing.assert_close(frames[2], hold[20]["video"][:, 0])  # resized exactly as clips are
