"""`gevrm train planner`: the tiny planner's flow loss drops on the tiny dataset; checkpoints rebuild it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.config import load_config
from gevrm_cli.errors import ConfigError
from gevrm_cli.models.masks import MaskConfig
from gevrm_cli.train.planner import PlannerTrainConfig, train_planner

from .conftest import RECIPE, one_thread, planner_cfg


def test_planner_loss_drops(tiny_planner) -> None:
    _, res = tiny_planner
    losses = [r["loss"] for r in res.history]
    assert len(losses) >= 6
    first, last = sum(losses[1:3]) / 2, sum(losses[-2:]) / 2
    assert last < 0.7 * first, losses


def test_planner_checkpoint_is_self_contained(tiny_planner, tiny_vae: Path) -> None:
    out, _ = tiny_planner
    state, config = ckpt.load_weights(out)
    assert config["kind"] == "planner" and config["planner"]["fps"] == 30.0
    assert any(k.startswith("vae.") for k in state) and any(k.startswith("stdit.") for k in state)
    cond = config["mask_conditioning"]  # 9-frame clips = 3 latents; the test-time 2 given in >= 25 %
    assert cond["unit"] == "latent frames" and cond["clip_latents"] == 3 and cond["prefix_rate"]["2"] >= 0.25
    vae_state, _ = ckpt.load_weights(tiny_vae)
    key = next(k for k in vae_state if k.endswith("weight"))
    assert torch.equal(state["vae." + key], vae_state[key])  # the frozen VAE travelled unchanged


def test_planner_config_refuses_untrained_conditioning(tiny_h5: Path, tmp_path: Path) -> None:
    paper_masks = [f"planner.masks.{k}={v}" for k, v in MaskConfig().as_dict().items()]
    with pytest.raises(ConfigError, match="0.0[0-9]% of training masks at 5 latent frames"):
        load_config(PlannerTrainConfig, RECIPE, ["clips.frames=17", *paper_masks], data=str(tiny_h5))
    with pytest.raises(ConfigError, match="leave nothing to generate"):
        load_config(PlannerTrainConfig, RECIPE, ["clips.frames=5"], data=str(tiny_h5))


def test_planner_refuses_a_planner_as_vae(tiny_h5: Path, tiny_planner, tmp_path: Path) -> None:
    out, _ = tiny_planner
    with pytest.raises(ConfigError, match="not a VAE"):
        train_planner(planner_cfg(tiny_h5, tmp_path, out, steps=1))


def test_pre_encoded_latents_train_the_planner(
    tiny_h5: Path, tiny_vae: Path, tiny_planner, tmp_path: Path
) -> None:
    from gevrm_cli.cli.app import run
    from gevrm_cli.train.encode import LatentClips

    lat = tmp_path / "lat.h5"
    argv = [
        "encode",
        "--vae",
        str(tiny_vae),
        "--data",
        str(tiny_h5),
        "--out",
        str(lat),
        "--device",
        "cpu",
        "--json",
    ]
    argv += ["--set", "clips.frames=9", "--set", "clips.size=32", "--set", "clips.stride=2"]
    assert run(argv) == 0
    clips = LatentClips(lat)
    assert clips[0]["latents"].shape == (4, 3, 4, 4) and clips.clips.frames == 9
    assert clips.texts[0] == "open the drawer"
    with one_thread():
        res = train_planner(planner_cfg(lat, tmp_path / "p", steps=3))  # no --vae: taken from the file
    assert res.steps == 3
    stored = ckpt.read_checkpoint_config(tmp_path / "p")
    assert stored["clips"]["frames"] == 9 and stored["vae"] == str(
        tiny_vae.resolve() / "checkpoints" / "00000010"
    )
    planner_dir, _ = tiny_planner
    with pytest.raises(ConfigError, match="differs from the VAE"):
        train_planner(planner_cfg(lat, tmp_path / "q", vae=planner_dir, steps=1))


def test_the_latents_recipe_trains_on_the_test_time_prefix_with_timesteps_shifted_to_noise() -> None:
    """planner_latents.yaml overrides planner.yaml only where its header says (README "What caps GEVRM's goals")."""
    from gevrm_cli.config import load_config
    from gevrm_cli.policies.gevrm.algorithm1 import check_planner_condition
    from gevrm_cli.train.planner import PlannerTrainConfig

    base = load_config(PlannerTrainConfig, "recipes/minicalvin/planner.yaml", data="x.h5")
    lat = load_config(PlannerTrainConfig, "recipes/minicalvin/planner_latents.yaml", data="x.h5")
    assert (base.planner.flow.loc, lat.planner.flow.loc) == (0.0, 1.0)
    assert check_planner_condition(base.planner, 5, 17)["train_mask_rate"] < 0.5
    assert check_planner_condition(lat.planner, 5, 17)["train_mask_rate"] == pytest.approx(1.0)
    assert lat.clips.hold_past_window and not base.clips.hold_past_window
    assert (lat.train.steps, lat.train.batch_size, lat.train.lr) == (3000, 32, base.train.lr)
    assert lat.planner.stdit == base.planner.stdit and lat.clips.frame_interval == base.clips.frame_interval
