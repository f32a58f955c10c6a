"""`gevrm train policy`: samples, goal relabelling, paired augmentation, CLI smoke + resume, embeddings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from gevrm_cli.cli.app import run
from gevrm_cli.config import load_config
from gevrm_cli.data.loader import GoalSpec
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.errors import ConfigError
from gevrm_cli.policies.gevrm.factory import load_policy_model
from gevrm_cli.train.policy import (
    AugmentConfig,
    PolicyDataConfig,
    PolicyDataset,
    PolicyTrainConfig,
    augment_pair,
    build_policy,
)

RECIPE = Path(__file__).resolve().parents[2] / "recipes" / "minicalvin" / "policy.yaml"
TINY = [
    "model.goal_fusion=late",  # the paper's two encoders with SA (the CPU recipe fuses early)
    "model.sa_lambda=1.0",
    "model.lowdim=[]",  # the tiny dataset has no robot_obs
    "model.encoder.depths=[1]",
    "model.encoder.base_width=8",
    "model.image_size=32",
    "model.alignment.num_prototypes=16",
    "model.score.hidden_dim=32",
    "model.score.num_blocks=1",
    "train.batch_size=4",
    "train.warmup_steps=1",
    "train.log_every=1",
    "train.ckpt_every=2",
    "train.schedule=constant",  # a cosine schedule depends on train.steps, which the resume below extends
]


def _sets(items: list[str]) -> list[str]:
    return [x for item in items for x in ("--set", item)]


def test_samples_relabel_goals_inside_the_episode_and_pad_chunks(tiny_h5):
    cfg = PolicyDataConfig(goal=GoalSpec(mode="uniform", min_offset=2, max_offset=5))
    ds = PolicyDataset(tiny_h5, cfg, horizon=4, image_size=16)
    with GevrmFile(tiny_h5) as f:
        acts = f.read("rel_actions")
        starts, lengths = f.episode_starts, f.episode_lengths
    assert len(ds) == 90  # every frame of the 3 x 30-frame episodes is a sample
    offsets = []
    for i in range(len(ds)):
        s = ds[i]
        ep, row = s["episode"], s["row"]
        end = starts[ep] + lengths[ep] - 1
        goal = row + s["goal_offset"]
        assert row <= goal <= end
        if row + 5 <= end:
            offsets.append(s["goal_offset"])
            assert 2 <= s["goal_offset"] <= 5
        want = acts[np.minimum(np.arange(row, row + 4), end)]
        np.testing.assert_allclose(s["actions"].numpy(), want)  # padded by repeating the last action
        assert (
            s["obs"].shape == (3, 16, 16) and s["obs"].dtype == torch.uint8 and s["goal"].shape == (3, 16, 16)
        )
    assert set(offsets) == {2, 3, 4, 5}
    fixed = PolicyDataset(tiny_h5, PolicyDataConfig(goal=GoalSpec(mode="fixed", offset=3)), 1, 16)
    assert fixed[0]["goal_offset"] == 3 and fixed[29]["goal_offset"] == 0  # clipped at the episode end


def test_augmentation_uses_the_same_parameters_for_obs_and_goal():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(4, 3, 24, 24, generator=g)
    other = torch.rand(4, 3, 24, 24, generator=g)
    a, b = augment_pair(x, x.clone(), AugmentConfig(), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)  # identical inputs → identical outputs: one draw per pair
    assert not torch.allclose(a, x, atol=1e-3) and float(a.min()) >= 0.0 and float(a.max()) <= 1.0
    a2, b2 = augment_pair(x, other, AugmentConfig(), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a2, a)  # the obs result does not depend on the goal image
    assert not torch.allclose(a2, b2)
    ident = AugmentConfig(
        crop_scale=(1, 1), crop_ratio=(1, 1), brightness=0, contrast=(1, 1), saturation=(1, 1), hue=0
    )
    c, _ = augment_pair(x, other, ident, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(c, x, atol=1e-4, rtol=0)


def test_normalised_actions_take_the_dataset_stats(tiny_h5):
    cfg = load_config(
        PolicyTrainConfig, RECIPE, [*TINY, "model.action_norm=normal", "model.gripper_binarize=false"]
    )
    with GevrmFile(tiny_h5) as f:
        stats = f.stats["rel_actions"]
    model = build_policy(cfg, stats)
    assert model.config.action_mean == pytest.approx(stats["mean"])
    assert model.config.action_std == pytest.approx(stats["std"])


def test_cli_trains_resumes_and_embeds(tiny_h5, tmp_path):
    out = tmp_path / "run"
    args = [
        "train",
        "policy",
        "--recipe",
        str(RECIPE),
        "--data",
        str(tiny_h5),
        "--out",
        str(out),
        *_sets(TINY),
    ]
    assert run([*args, "--steps", "2", "--json"]) == 0
    last = out / "checkpoints" / "last"
    stored = json.loads((last / "config.json").read_text())
    assert stored["kind"] == "policy" and stored["model"]["image_size"] == 32 and stored["step"] == 2
    assert (last / "ema.safetensors").is_file()
    assert run([*args, "--steps", "4", "--resume", "--json"]) == 0
    assert json.loads((last / "config.json").read_text())["step"] == 4
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4] and all("sa_loss" in r and "bc_loss" in r for r in rows)
    straight = tmp_path / "straight"
    args2 = [*args[:4], "--data", str(tiny_h5), "--out", str(straight), *_sets(TINY)]
    assert run([*args2, "--steps", "4", "--json"]) == 0
    from safetensors.torch import load_file

    a, b = (
        load_file(str(last / "model.safetensors")),
        load_file(str(straight / "checkpoints/last/model.safetensors")),
    )
    assert all(torch.equal(a[k], b[k]) for k in a)  # 2 + resume 2 == 4 straight, bit for bit
    model = load_policy_model(last)
    x = torch.rand(2, 3, 32, 32)
    assert model.sample(x, x, steps=3).shape == (2, 4, 7)
    assert run([*args, "--steps", "2"]) == 2  # refuses to mix runs without --resume/--overwrite

    emb = tmp_path / "emb.h5"
    assert (
        run(["embed", str(last), "--data", str(tiny_h5), "--out", str(emb), "--max-samples", "20", "--json"])
        == 0
    )
    import h5py

    with h5py.File(emb) as f:
        # 8 channels, spatial-softmax head (recipe): an (x, y) keypoint per channel
        assert f["z"].shape == (20, 16) and f["z_hat"].shape == (20, 16)
        np.testing.assert_allclose(np.linalg.norm(f["z"][:], axis=1), 1.0, rtol=1e-5)
        assert f["cluster_z"].shape == (20,) and f.attrs["format"] == "gevrm-embeddings"
        tasks = [t.decode() if isinstance(t, bytes) else t for t in f["task"][:]]
        assert set(tasks) <= {"open_drawer", "turn_on_lightbulb", "push_red_block_left"}
        assert (f["goal_frame"][:] >= f["frame"][:]).all()
        clean_z, clean_frames = f["z"][:], f["frame"][:]
    noisy = tmp_path / "noisy.npz"
    assert (
        run(
            [
                "embed",
                str(last),
                "--data",
                str(tiny_h5),
                "--out",
                str(noisy),
                "--max-samples",
                "20",
                "--perturb",
                "noise",
                "--json",
            ]
        )
        == 0
    )
    d = np.load(noisy)
    np.testing.assert_array_equal(d["frame"], clean_frames)  # the same frames as the clean export
    assert not np.allclose(d["z"], clean_z, atol=1e-4)  # perturbed pixels move the encodings


def test_cli_rejects_a_bad_recipe_value(tiny_h5, tmp_path):
    code = run(
        [
            "train",
            "policy",
            "--recipe",
            str(RECIPE),
            "--data",
            str(tiny_h5),
            "--out",
            str(tmp_path / "r"),
            "--set",
            "model.horizon=0",
        ]
    )
    assert code == 2 and not (tmp_path / "r" / "checkpoints").exists()


@pytest.mark.parametrize(
    ("conv", "values", "expected"),
    [
        ((6, 1.0, -1.0), [-0.01, 0.0, 0.4], [-1.0, 1.0, 1.0]),  # CALVIN: sign rule, 0 is open
        ((6, 1.0, 0.0), [0.2, 0.49, 0.7], [0.0, 0.0, 1.0]),  # Bridge {0, 1}, 1 = open
        ((6, 0.0, 1.0), [0.2, 0.7, 1.3], [0.0, 1.0, 1.0]),  # UR5 teleop, 1 = closed
    ],
)
def test_gripper_binarisation_follows_the_dataset_convention(conv, values, expected) -> None:
    from gevrm_cli.data.schema import GRIPPER_CONVENTION, gripper_convention

    cfg = load_config(PolicyTrainConfig, RECIPE, TINY, data="x.h5")
    space = {GRIPPER_CONVENTION: {"rel_actions": gripper_convention(*conv)}}
    model = build_policy(cfg, {}, space)
    assert (model.config.gripper_open, model.config.gripper_closed) == conv[
        1:
    ]  # stored in the checkpoint config
    a = torch.zeros(1, len(values), 7)
    a[0, :, 6] = torch.tensor(values)
    assert model.postprocess(a)[0, :, 6].tolist() == expected


def test_gripper_binarisation_refused_when_the_dataset_states_no_convention() -> None:
    cfg = load_config(PolicyTrainConfig, RECIPE, TINY, data="lerobot.h5")
    with pytest.raises(ConfigError, match="lerobot.h5: its action_space states no gripper convention"):
        build_policy(cfg, {}, {"actions": "LeRobot 'action'"})
    off = load_config(PolicyTrainConfig, RECIPE, [*TINY, "model.gripper_binarize=false"], data="lerobot.h5")
    a = torch.full((1, 1, 7), 0.3)
    assert torch.equal(build_policy(off, {}, {}).postprocess(a), a)
    explicit = [*TINY, "model.gripper_from_dataset=false", "model.gripper_open=0", "model.gripper_closed=1"]
    explicit.append("model.gripper_threshold=0.5")
    m = build_policy(load_config(PolicyTrainConfig, RECIPE, explicit, data="lerobot.h5"), {}, {})
    assert m.postprocess(a)[0, 0, 6].item() == 0.0


def test_training_does_not_depend_on_the_number_of_loader_workers(tiny_h5, tmp_path):
    from safetensors.torch import load_file

    def train(workers: int) -> dict[str, torch.Tensor]:
        out = tmp_path / f"w{workers}"
        args = ["train", "policy", "--recipe", str(RECIPE), "--data", str(tiny_h5), "--out", str(out)]
        assert run([*args, *_sets([*TINY, f"train.num_workers={workers}"]), "--steps", "3", "--json"]) == 0
        return load_file(str(out / "checkpoints" / "last" / "model.safetensors"))

    # Batches come through SharedDataLoader's slots; each sample's goal offset is drawn from its
    # own seed, so 1 and 2 workers train the same weights (a run without workers draws from the
    # trainer's RNG instead, and differs).
    a, b = train(1), train(2)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_lowdim_noise_perturbs_state_inputs_but_not_the_task_one_hot() -> None:
    from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig, ScoreNetConfig
    from gevrm_cli.policies.gevrm.factory import build_policy_model
    from gevrm_cli.train.augment import AugmentConfig
    from gevrm_cli.train.policy import make_loss

    keys = ["robot_obs", "task"]
    cfg = PolicyModelConfig(
        kind="state", lowdim=keys, lowdim_mean=[0.0] * 52, lowdim_std=[2.0] * 18 + [1.0] * 34,
        score=ScoreNetConfig(hidden_dim=8, num_blocks=1),
    )  # fmt: skip
    model = build_policy_model(cfg)
    seen = []
    real_forward = model.forward
    model.forward = lambda obs, goal, actions, lowdim=None: (
        seen.append(lowdim),
        real_forward(obs, goal, actions, lowdim=lowdim),
    )[1]  # type: ignore[method-assign]
    low = torch.zeros(256, 52)
    low[:, 18 + 3] = 1.0
    batch = {"obs": torch.zeros(0), "goal": torch.zeros(0), "actions": torch.zeros(256, 4, 7), "lowdim": low}
    make_loss(AugmentConfig(enabled=True, lowdim_noise=0.5))(model, batch)
    noisy = seen[-1]
    assert float(noisy[:, :18].std()) == pytest.approx(0.5 * 2.0, rel=0.1)  # in units of each input's std
    assert torch.equal(noisy[:, 18:], low[:, 18:])
    make_loss(AugmentConfig(enabled=True))(model, batch)
    assert torch.equal(seen[-1], low)
