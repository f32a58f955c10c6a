"""WindowDataset: windows stay inside episodes, goals are future frames, workers open lazily."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from gevrm_cli.data.loader import GoalSpec, WindowDataset
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.errors import ConfigError, DatasetFormatError


def test_windows_never_cross_episodes(calvin_h5: Path) -> None:
    ds = WindowDataset(calvin_h5, window=16, keys=("rel_actions", "robot_obs"))
    assert len(ds) == (60 - 15) + (72 - 15)
    with open_dataset(calvin_h5) as f:
        for i in (0, 44, 45, len(ds) - 1):
            s = ds[i]
            assert s["rgb_static"].shape == (16, 3, 64, 64) and s["rgb_static"].dtype == torch.uint8
            row = s["row"]
            np.testing.assert_array_equal(
                s["rgb_static"].numpy().transpose(0, 2, 3, 1), f.read_frames("rgb_static", row, row + 16)
            )
            np.testing.assert_allclose(
                s["rel_actions"].numpy(), f.read("rel_actions", row, row + 16), rtol=1e-6
            )
            start, length = f.episode_starts[s["episode"]], f.episode_lengths[s["episode"]]
            assert start <= row and row + 16 <= start + length


def test_stride_and_resize(calvin_h5: Path) -> None:
    ds = WindowDataset(calvin_h5, window=5, stride=3, resize=(32, 32))
    s = ds[0]
    assert s["rgb_static"].shape == (5, 3, 32, 32)
    assert len(ds) == (60 - 13 + 1) + (72 - 13 + 1)


def test_each_camera_its_own_size_and_goals_only_where_asked(calvin_h5: Path) -> None:
    cams = ("rgb_static", "rgb_gripper")
    sizes = {"rgb_static": (32, 32), "rgb_gripper": (16, 16)}
    ds = WindowDataset(calvin_h5, window=2, cameras=cams, resize=sizes, goal=GoalSpec("fixed", offset=3),
                       goal_cameras=("rgb_static",))  # fmt: skip
    s = ds[0]
    assert s["rgb_static"].shape == (2, 3, 32, 32) and s["rgb_gripper"].shape == (2, 3, 16, 16)
    assert s["goal.rgb_static"].shape == (3, 32, 32) and "goal.rgb_gripper" not in s
    with pytest.raises(ConfigError, match="goal_cameras"):
        WindowDataset(calvin_h5, cameras=("rgb_static",), goal_cameras=("rgb_gripper",))


def test_lang_windows_and_goals(calvin_h5: Path) -> None:
    ds = WindowDataset(calvin_h5, window=8, goal=GoalSpec("uniform", 1, 10), lang_only=True)
    with open_dataset(calvin_h5) as f:
        lang = f.lang
        for i in range(0, len(ds), 7):
            s = ds[i]
            li = s["lang_index"]
            assert s["instruction"] == lang.ann[li]
            g = s["row"] + 7 + s["goal_offset"]
            assert 1 <= s["goal_offset"] <= 10 or g == lang.end[li] - 1
            assert g <= lang.end[li] - 1
            np.testing.assert_array_equal(
                s["goal.rgb_static"].numpy().transpose(1, 2, 0), f.read_frames("rgb_static", g, g + 1)[0]
            )
    a, b = ds[3]["goal_offset"], ds[3]["goal_offset"]
    assert a == b  # deterministic per (seed, epoch, index)
    offs = {ds.goal_row(3)}
    for e in range(10):
        ds.set_epoch(e)
        offs.add(ds.goal_row(3))
    assert len(offs) > 1  # reseeded per epoch


def test_fixed_and_last_goal(calvin_h5: Path) -> None:
    ds = WindowDataset(calvin_h5, window=4, goal=GoalSpec("fixed", offset=5))
    s = ds[0]
    assert s["goal_offset"] == 5
    last = WindowDataset(calvin_h5, window=4, goal=GoalSpec("last"))
    assert last.goal_row(0) == 59


def test_empty_selection_says_why(calvin_h5: Path) -> None:
    with pytest.raises(
        DatasetFormatError, match="window 100 x stride 1 = 100 frames; longest kept episode 72"
    ):
        WindowDataset(calvin_h5, window=100)
    with pytest.raises(DatasetFormatError, match="scenes A keep 0"):
        WindowDataset(calvin_h5, window=4, scenes=("A",))
    with pytest.raises(DatasetFormatError, match="no camera 'rgb_left'"):
        WindowDataset(calvin_h5, cameras=("rgb_left",))
    with pytest.raises(ConfigError):
        GoalSpec("uniform", 5, 2)


def test_pickles_without_handle_and_works_in_workers(calvin_h5: Path) -> None:
    ds = WindowDataset(calvin_h5, window=4)
    ds[0]
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._f is None
    dl = torch.utils.data.DataLoader(
        ds, batch_size=8, num_workers=2, shuffle=True, generator=torch.Generator().manual_seed(0)
    )
    batch = next(iter(dl))
    assert batch["rgb_static"].shape == (8, 4, 3, 64, 64)


@pytest.mark.parametrize("codec", ["lz4", "none", "jpeg"])
def test_window_reads_match_frames_for_every_codec(calvin_split: Path, tmp_path: Path, codec: str) -> None:
    """One hyperslab read + channel split gives exactly the transposed frames (stride, resize and
    goal frames included), and the camera's chunk cache is sized for the window."""
    from gevrm_cli.data.codecs import resize_frames
    from gevrm_cli.data.ingest.calvin import CalvinOptions, ingest_calvin
    from gevrm_cli.data.reader import window_cache_bytes

    out = tmp_path / f"{codec}.h5"
    ingest_calvin(calvin_split, CalvinOptions(out=out, codec=codec))
    ds = WindowDataset(out, window=5, stride=3, resize=(24, 40), goal=GoalSpec("fixed", offset=2))
    with open_dataset(out) as f:
        for i in (0, 7, len(ds) - 1):
            s = ds[i]
            r = s["row"]
            want = resize_frames(f.read_frames("rgb_static", r, r + 13, 3), (24, 40))
            assert s["rgb_static"].shape == (5, 3, 24, 40) and s["rgb_static"].is_contiguous()
            np.testing.assert_array_equal(s["rgb_static"].numpy(), want.transpose(0, 3, 1, 2))
            g = r + 12 + s["goal_offset"]
            goal = resize_frames(f.read_frames("rgb_static", g, g + 1), (24, 40))[0]
            np.testing.assert_array_equal(s["goal.rgb_static"].numpy(), goal.transpose(2, 0, 1))
    ds._file()
    cam = ds._cams["rgb_static"]
    if codec != "jpeg":
        nslots, nbytes, _ = cam.id.get_access_plist().get_chunk_cache()
        assert nbytes == window_cache_bytes(cam, 13) < 2**20 and nslots > 13


def test_split_channels_and_chunk_choice() -> None:
    from gevrm_cli.data.codecs import split_channels
    from gevrm_cli.data.schema import DEFAULT_CHUNK_FRAMES, chunk_frames_for_window

    x = np.random.default_rng(0).integers(0, 255, (4, 6, 5, 3), dtype=np.uint8)
    np.testing.assert_array_equal(split_channels(x), x.transpose(0, 3, 1, 2))
    np.testing.assert_array_equal(split_channels(x[..., :1]), x[..., :1].transpose(0, 3, 1, 2))
    assert split_channels(x[:0]).shape == (0, 3, 6, 5)
    assert [chunk_frames_for_window(w) for w in (1, 4, 16, 64)] == [1, 2, 4, 8] and DEFAULT_CHUNK_FRAMES == 4
