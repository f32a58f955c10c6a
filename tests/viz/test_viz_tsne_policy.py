"""`gevrm viz tsne --policy CKPT --compare CKPT --data X.h5`: embeds with the policy's encoders, end to end."""

from __future__ import annotations

from pathlib import Path

import torch
from viz_helpers import rrd_entities

from gevrm_cli.cli.app import run

RECIPE = Path(__file__).resolve().parents[2] / "recipes" / "minicalvin" / "policy.yaml"
TINY = [
    "model.goal_fusion=late",  # z and ẑ need two encoders (the CPU recipe fuses early)
    "model.encoder.depths=[1]",
    "model.encoder.base_width=8",
    "model.image_size=32",
    "model.alignment.num_prototypes=16",
    "model.score.hidden_dim=32",
    "model.score.num_blocks=1",
    "train.batch_size=4",
    "train.warmup_steps=1",
]


def _train(data: Path, out: Path, sa_lambda: float) -> Path:
    sets = [x for s in [*TINY, f"model.sa_lambda={sa_lambda}"] for x in ("--set", s)]
    args = ["train", "policy", "--recipe", str(RECIPE), "--data", str(data), "--out", str(out), *sets]
    assert run([*args, "--steps", "1", "--json"]) == 0
    return out / "checkpoints" / "last"


def test_policy_and_compare_views(calvin_h5: Path, tmp_path: Path) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        sa = _train(calvin_h5, tmp_path / "sa", 1.0)
        nosa = _train(calvin_h5, tmp_path / "nosa", 0.0)
        rrd = tmp_path / "t.rrd"
        args = ["viz", "tsne", "--policy", str(sa), "--compare", str(nosa), "--data", str(calvin_h5)]
        assert run([*args, "--max-points", "40", "--iters", "100", "--save", str(rrd), "--json"]) == 0
    finally:
        torch.set_num_threads(threads)
    ents = rrd_entities(rrd)
    for name in ("policy", "compare"):
        assert ents[f"/tsne/{name}/by_task/current"]["static_rows"] == 1
        assert ents[f"/tsne/{name}/by_time/goal"]["static_rows"] == 1
    import dataclasses

    from gevrm_cli.train.embed import EmbedConfig

    if "perturb" not in {f.name for f in dataclasses.fields(EmbedConfig)}:
        assert (
            run([*args, "--perturb", "noise", "--save", str(rrd)]) == 2
        )  # embed cannot perturb yet: clear error
