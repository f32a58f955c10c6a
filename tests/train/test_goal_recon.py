"""Training goals through the planner's VAE (`dataset.goal_recon`): which frames, which clip, how often."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gevrm_cli.data.loader import GoalSpec
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.errors import ConfigError
from gevrm_cli.models.planner import clip_rows, frames_to_pixels, pixels_to_frames
from gevrm_cli.policies.gevrm.factory import load_video_vae
from gevrm_cli.train.goal_recon import GoalReconConfig, goal_rows, reconstruct_goals
from gevrm_cli.train.policy import PolicyDataConfig, PolicyDataset


def test_clip_rows_end_on_the_goal_and_clamp_to_the_window_start() -> None:
    assert clip_rows(20, 0, 5, 4).tolist() == [4, 8, 12, 16, 20]
    assert clip_rows(10, 4, 5, 2).tolist() == [4, 4, 6, 8, 10]


def _dataset(path: Path, mode: str = "last") -> PolicyDataset:
    cfg = PolicyDataConfig(goal=GoalSpec(mode=mode), lang_only=True)  # type: ignore[arg-type]
    return PolicyDataset(path, cfg, horizon=2, image_size=32)


def test_reconstructed_goals_are_the_vaes_last_clip_frame_and_replace_goals_at_the_stated_rate(
    tiny_h5: Path, tiny_vae: Path
) -> None:
    data = _dataset(tiny_h5)
    rows, firsts = goal_rows(data.windows)
    # one goal per language window (3 windows of 30 frames): its last frame, clips start at its first
    assert rows.tolist() == [29, 59, 89] and firsts.tolist() == [0, 30, 60]
    cfg = GoalReconConfig(vae=str(tiny_vae), frames=9, interval=3, batch_size=2)
    rec = reconstruct_goals(tiny_h5, "rgb_static", rows, firsts, 32, cfg)
    assert rec.shape == (3, 3, 32, 32) and rec.dtype == np.uint8

    vae = load_video_vae(tiny_vae)
    with GevrmFile(tiny_h5) as f:
        ds = f.open_camera("rgb_static")
        clip = np.stack([f.read_chw(ds, int(r), int(r) + 1, 1, (32, 32))[0] for r in clip_rows(59, 30, 9, 3)])
        real = f.read_chw(ds, 59, 60, 1, (32, 32))[0]
    with torch.no_grad():
        x = frames_to_pixels(torch.from_numpy(clip.transpose(0, 2, 3, 1))[None])
        want = pixels_to_frames(vae.decode(vae.encode(x, sample=False), 9))[0, -1].permute(2, 0, 1).numpy()
    np.testing.assert_array_equal(rec[1], want)
    assert np.abs(rec[1].astype(int) - real).mean() > 0  # a 10-step VAE does not copy its input

    data.use_reconstructed_goals(rows, rec, prob=1.0)
    for i in (0, len(data) // 2, len(data) - 1):
        goal_row = int(data.windows.rows[i]) + int(data.windows[i]["goal_offset"])
        np.testing.assert_array_equal(data[i]["goal"].numpy(), rec[rows.tolist().index(goal_row)])
    data.use_reconstructed_goals(rows, rec, prob=0.0)
    assert not any(np.array_equal(data[i]["goal"].numpy(), rec[0]) for i in range(5))
    data.use_reconstructed_goals(rows, rec, prob=0.5)
    torch.manual_seed(0)
    hits = sum(any(np.array_equal(data[i]["goal"].numpy(), r) for r in rec) for i in range(0, len(data), 1))
    assert 0.3 < hits / len(data) < 0.7


def test_goal_recon_refuses_goals_that_do_not_repeat_and_non_vae_checkpoints(
    tiny_h5: Path, tmp_path: Path
) -> None:
    with pytest.raises(ConfigError, match="goal.mode=last"):
        goal_rows(_dataset(tiny_h5, mode="uniform").windows)
    with pytest.raises(ConfigError, match="prob"):
        GoalReconConfig(vae="x", prob=1.5)
    with pytest.raises(Exception, match=str(tmp_path / "missing")):
        load_video_vae(tmp_path / "missing")


@pytest.mark.parametrize("residual", [False, True])
def test_oracle_goals_through_a_vae_are_its_decoding_of_the_clip_ending_on_the_goal(
    tiny_h5: Path, tiny_vae: Path, residual: bool
) -> None:
    from gevrm_cli.evaluation.oracle_goals import OracleGoals
    from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig

    cfg = GevrmPolicyConfig(
        goals="oracle", goal_select="final", condition_frames=1, goal_frames=9, replan_every=4,
        oracle_vae=str(tiny_vae), oracle_vae_interval=3, goal_residual=residual,
    )  # fmt: skip
    with GevrmFile(tiny_h5) as f:
        ds = f.open_camera("rgb_static")
        frames = [f.read_chw(ds, r, r + 1, 1, (32, 32))[0].transpose(1, 2, 0).copy() for r in range(30)]
    src = OracleGoals(cfg)
    src.record(frames)
    plan = src.plan([frames[0]], "a", torch.Generator())
    assert plan.shape == (8, 32, 32, 3) and plan.dtype == torch.uint8
    # the clip: the current frame, then 8 frames 3 steps apart ending on the final one (29)
    rows = [0] + [max(0, 29 - 3 * (7 - m)) for m in range(8)]
    vae = load_video_vae(tiny_vae)
    with torch.no_grad():
        x = frames_to_pixels(torch.from_numpy(np.stack([frames[r] for r in rows]))[None])
        rec = pixels_to_frames(vae.decode(vae.encode(x, sample=False), 9))[0]
    want = rec[-1]
    if residual:
        want = (
            (torch.from_numpy(frames[0]).int() + rec[-1].int() - rec[0].int()).clamp(0, 255).to(torch.uint8)
        )
    assert torch.equal(plan[0], want) and torch.equal(plan[-1], want)
    assert src.fork()._vae is src._vae  # forks share the loaded VAE
    with pytest.raises(ValueError, match="oracle_vae"):
        GevrmPolicyConfig(goals="planner", oracle_vae=str(tiny_vae), goal_frames=51)
