"""`gevrm encode` under torchrun (2 gloo processes: each rank its slice, rank 0 merges one file) and
with the released Open-Sora VAE folder as --vae (a tiny fake of the published key layout)."""

from __future__ import annotations

import dataclasses
import socket
from pathlib import Path

import h5py
import pytest
import torch

from gevrm_cli.errors import ConfigError
from gevrm_cli.train.encode import OPENSORA_VAE, EncodeConfig, LatentClips, encode_latents

from .conftest import CLIPS, RECIPE, planner_cfg


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def released_vae(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    """A fake hpcai-tech/OpenSora-VAE-v1.2 folder at the tiny recipe's VAE architecture."""
    from gevrm_cli.config import load_config
    from gevrm_cli.testing.opensora import write_fake_opensora_vae
    from gevrm_cli.train.planner import PlannerTrainConfig

    arch = load_config(PlannerTrainConfig, RECIPE, CLIPS, data="x.h5").planner.vae
    return write_fake_opensora_vae(tmp_path_factory.mktemp("w") / "OpenSora-VAE-v1.2", arch), arch


def _cfg(vae: Path, arch: object, data: Path, out: Path) -> EncodeConfig:
    from gevrm_cli.config import load_config

    clips = load_config(EncodeConfig, None, CLIPS, vae=str(vae), data=str(data)).clips
    return EncodeConfig(
        vae=str(vae), vae_model=arch, data=str(data), out=str(out), clips=clips, sample=False, device="cpu"
    )  # type: ignore[arg-type]


def test_two_rank_encode_merges_what_one_process_writes(
    tiny_h5: Path, released_vae: tuple[Path, object], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import multiprocessing as mp

    from . import _encode_worker

    folder, arch = released_vae
    one = encode_latents(_cfg(folder, arch, tiny_h5, tmp_path / "one.h5"))
    cfg = _cfg(folder, arch, tiny_h5, tmp_path / "two.h5")
    port = _free_port()
    child = mp.get_context("spawn").Process(target=_encode_worker.run, args=(1, 2, port, cfg))
    child.start()
    with monkeypatch.context() as m:
        for k, v in _encode_worker.torchrun_env(0, 2, port).items():
            m.setenv(k, v)
        _encode_worker.run(0, 2, port, cfg, set_env=False)
    child.join(timeout=120)
    assert child.exitcode == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.h5", "two.h5"]  # no part file left
    a, b = LatentClips(tmp_path / "one.h5"), LatentClips(tmp_path / "two.h5")
    assert len(a) == len(b) == one["clips"] and a.texts == b.texts and one["clips"] >= 3
    with h5py.File(a.path) as fa, h5py.File(b.path) as fb:
        torch.testing.assert_close(torch.from_numpy(fb["latents"][...]), torch.from_numpy(fa["latents"][...]))
        assert fb.attrs["vae_kind"] == OPENSORA_VAE and fb.attrs["vae"] == str(folder.resolve())


def test_released_vae_latents_train_the_planner(
    tiny_h5: Path, released_vae: tuple[Path, object], tmp_path: Path
) -> None:
    from gevrm_cli import checkpoint as ckpt
    from gevrm_cli.models.checkpoints_opensora import CheckpointMismatchError
    from gevrm_cli.train.planner import train_planner

    folder, arch = released_vae
    lat = tmp_path / "lat.h5"
    encode_latents(_cfg(folder, arch, tiny_h5, lat))
    res = train_planner(planner_cfg(lat, tmp_path / "p", steps=2))  # the file names the released VAE
    assert res.steps == 2
    stored = ckpt.read_checkpoint_config(tmp_path / "p")
    assert stored["pretrained"]["vae_init"]["path"] == str((folder / "model.safetensors").resolve())
    state, _ = ckpt.load_weights(tmp_path / "p")
    from safetensors.torch import load_file

    released = load_file(str(folder / "model.safetensors"))
    k = next(iter(released))
    assert torch.equal(state["vae." + k], released[k])  # the planner's frozen VAE is the released one
    with pytest.raises(ConfigError, match="differs from the released VAE"):
        train_planner(planner_cfg(lat, tmp_path / "q", vae=tmp_path / "p", steps=1))
    wrong = dataclasses.replace(arch, temporal=dataclasses.replace(arch.temporal, filters=16))  # type: ignore[type-var]
    with pytest.raises(CheckpointMismatchError):
        encode_latents(_cfg(folder, wrong, tiny_h5, tmp_path / "bad.h5"))
