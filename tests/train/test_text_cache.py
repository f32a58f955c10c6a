"""T5 embeddings in training: computed once (rank 0) into the run's text_cache.safetensors, reused on
--resume without loading T5, and served to evaluation from the run folder; a fake T5 of the published
key layout (``gevrm_cli.testing.t5``) stands in for the 19 GB checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.config import load_config
from gevrm_cli.errors import GevrmError
from gevrm_cli.instructions import VAL_INSTRUCTIONS
from gevrm_cli.models import planner as planner_mod
from gevrm_cli.models.text import TEXT_CACHE_FILE, TextEmbeddingCache
from gevrm_cli.policies.gevrm.factory import load_planner
from gevrm_cli.testing.t5 import FakeT5Encoder
from gevrm_cli.train.planner import PlannerTrainConfig, prepare_text_cache, train_planner

from .conftest import CLIPS, RECIPE, TASKS


def _cfg(data: Path, vae: Path, out: Path, t5: Path, **train) -> PlannerTrainConfig:
    text = ["planner.text.kind=t5", f"planner.text.t5_path={t5}", "planner.text.t5_dim=32"]
    t = {"steps": 2, "batch_size": 2, "device": "cpu", "out": str(out), "warmup_steps": 1, **train}
    sets = [*CLIPS, *text, "planner.stdit.model_max_length=300", *(f"train.{k}={v}" for k, v in t.items())]
    return load_config(PlannerTrainConfig, RECIPE, sets, data=str(data), vae=str(vae))


def test_t5_runs_once_per_instruction_and_never_again_on_resume_or_in_eval(
    tiny_h5: Path, tiny_vae: Path, tmp_path: Path, fake_t5: Path
) -> None:
    out = tmp_path / "run"
    train_planner(_cfg(tiny_h5, tiny_vae, out, fake_t5, stop_after=1))
    want = {ann for _, ann in TASKS} | set(VAL_INSTRUCTIONS.values())
    assert FakeT5Encoder.loads == 1 and len(FakeT5Encoder.encoded) == len(want) == 37
    assert set(FakeT5Encoder.encoded) == want  # each once: the data's 3 and CALVIN's 34 validation prompts
    cache_file = out / TEXT_CACHE_FILE
    stored = ckpt.read_checkpoint_config(out)["planner"]["text"]
    assert stored["cache_path"] == str(cache_file.resolve()) and stored["t5_dim"] == 32
    assert set(TextEmbeddingCache.load(cache_file).entries) == want

    res = train_planner(_cfg(tiny_h5, tiny_vae, out, fake_t5, resume=True))
    assert res.start_step == 1 and res.steps == 2
    assert FakeT5Encoder.loads == 1 and len(FakeT5Encoder.encoded) == 37  # T5 not even loaded

    # evaluation on another machine: no T5 folder there, the run folder's cache serves CALVIN's prompts
    planner = load_planner(out, t5_path=str(tmp_path / "not-here"))
    prompt = VAL_INSTRUCTIONS["open_drawer"]
    clip = planner.generate(
        np.zeros((1, 1, 32, 32, 3), np.uint8), [prompt], num_frames=5, steps=1, cfg_scale=1.0
    )
    assert clip.shape == (1, 5, 32, 32, 3) and FakeT5Encoder.loads == 1
    emb, mask = TextEmbeddingCache.load(cache_file).lookup([prompt])
    got, got_mask = planner.encode_text([prompt])
    torch.testing.assert_close(got, emb, rtol=0, atol=0)
    assert torch.equal(got_mask, mask)


def test_the_other_ranks_wait_for_rank_0s_file_instead_of_running_t5(
    tmp_path: Path, fake_t5: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    text = planner_mod.TextConfig(kind="t5", t5_path=str(fake_t5), t5_dim=32)
    monkeypatch.setenv("RANK", "3")
    with pytest.raises(GevrmError, match="rank 0 did not write the text cache within 0s"):
        prepare_text_cache(text, ["open the drawer"], tmp_path, wait_s=0.0)
    monkeypatch.setenv("RANK", "0")
    done = prepare_text_cache(text, ["open the drawer"], tmp_path)
    monkeypatch.setenv("RANK", "3")
    assert prepare_text_cache(text, ["open the drawer"], tmp_path) == done
    assert FakeT5Encoder.loads == 1 and FakeT5Encoder.encoded.count("open the drawer") == 1


def test_a_given_cache_seeds_the_run_so_t5_is_not_needed_at_all(tmp_path: Path, fake_t5: Path) -> None:
    seed = planner_mod.TextConfig(kind="t5", t5_path=str(fake_t5), t5_dim=32)
    done = prepare_text_cache(seed, ["open the drawer"], tmp_path / "first")  # any earlier run's file
    elsewhere = planner_mod.TextConfig(
        kind="t5", t5_path=str(tmp_path / "gone"), t5_dim=32, cache_path=done.cache_path
    )
    again = prepare_text_cache(elsewhere, ["open the drawer"], tmp_path / "second")
    assert Path(again.cache_path).parent == (tmp_path / "second").resolve() and FakeT5Encoder.loads == 1
