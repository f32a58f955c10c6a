"""Recipe loading: typed coercion, overrides, unknown keys rejected, inheritance."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from gevrm_cli.config import load_config, parse_overrides, save_config
from gevrm_cli.errors import ConfigError


@dataclass
class Optim:
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)


@dataclass
class Cfg:
    steps: int = 10
    name: str = "x"
    use_ema: bool = False
    sizes: list[int] = field(default_factory=lambda: [1, 2])
    optim: Optim = field(default_factory=Optim)
    out: Path | None = None

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ConfigError("steps", self.steps, "must be >= 1")


def test_recipe_then_overrides_then_fixed(tmp_path: Path) -> None:
    base = tmp_path / "base.yaml"
    base.write_text("steps: 5\noptim:\n  lr: 0.01\n")
    child = tmp_path / "child.yaml"
    child.write_text("inherit: base.yaml\nname: tiny\n")
    cfg = load_config(Cfg, child, ["optim.lr=3e-4", "use_ema=true", "sizes=[4,5]"], steps=7)
    assert (
        cfg.steps == 7
        and cfg.name == "tiny"
        and cfg.optim.lr == 3e-4
        and cfg.use_ema is True
        and cfg.sizes == [4, 5]
    )
    assert cfg.optim.betas == (0.9, 0.999)
    save_config(cfg, tmp_path / "resolved.yaml")
    again = load_config(Cfg, tmp_path / "resolved.yaml")
    assert again == cfg


def test_errors_name_the_field(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="optim.lrr"):
        load_config(Cfg, None, ["optim.lrr=1"])
    with pytest.raises(ConfigError, match="steps"):
        load_config(Cfg, None, ["steps=abc"])
    with pytest.raises(ConfigError, match="steps=0"):
        load_config(Cfg, None, ["steps=0"])
    with pytest.raises(ConfigError, match="expected key=value"):
        parse_overrides(["oops"])
    with pytest.raises(ConfigError, match="file not found"):
        load_config(Cfg, tmp_path / "nope.yaml")


@pytest.mark.parametrize(
    ("stage", "block", "kept"),
    [
        ("policy", {"train": {"steps": 7}}, {("train", "eps"): 1e-8, ("train", "lr"): 3e-4, ("train", "steps"): 7}),
        ("policy", {"model": {"encoder": {"base_width": 8}}}, {("model", "encoder", "depths"): (3, 4, 6, 3)}),
        ("planner", {"planner": {"stdit": {"depth": 1}}}, {("planner", "stdit", "hidden_size"): 64,
                                                          ("planner", "text", "kind"): "hash"}),
        ("planner", {"train": {"lr": 0.5}}, {("train", "eps"): 1e-15, ("train", "steps"): None}),
        ("vae", {"model": {"temporal": {"filters": 4}}}, {("model", "spatial", "norm_num_groups"): 4}),
    ],
)  # fmt: skip
def test_a_partial_block_overrides_only_what_it_names(
    tmp_path: Path, stage: str, block: dict, kept: dict
) -> None:
    """A recipe's partial block merges onto the stage's own default for that block (not the nested
    class's defaults): e.g. a policy's ``train:`` keeps Adam eps 1e-8, not ``TrainConfig``'s 1e-15."""
    import yaml

    from gevrm_cli.train.planner import PlannerTrainConfig
    from gevrm_cli.train.policy import PolicyTrainConfig
    from gevrm_cli.train.vae import VAETrainConfig

    cls, fixed = {
        "policy": (PolicyTrainConfig, {"data": "x.h5"}),
        "planner": (PlannerTrainConfig, {"data": "x.h5", "vae": "v"}),
        "vae": (VAETrainConfig, {"data": "x.h5"}),
    }[stage]
    default = cls(**fixed)
    p = tmp_path / "r.yaml"
    p.write_text(yaml.safe_dump(block))
    cfg = load_config(cls, p, **fixed)
    for path, value in kept.items():
        got, want = cfg, default
        for part in path:
            got, want = getattr(got, part), getattr(want, part)
        if value is None:  # the default itself survives
            assert got == want, path
        else:
            assert got == (tuple(value) if isinstance(got, tuple) else value), (path, got)
