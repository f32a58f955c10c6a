"""`gevrm encode` encodes each dataset row's frame once (its spatial posterior cached) and draws per
clip: the file holds what encoding every clip's pixels in turn gives, draws included."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from gevrm_cli.train.clips import ClipsConfig, VideoClips
from gevrm_cli.train.encode import EncodeConfig, FramePosteriors, encode_latents
from gevrm_cli.train.vae import collate_clips, load_vae

CLIPS = ClipsConfig(frames=9, size=32, stride=2, frame_interval=1)


def _pixel_encode(
    vae: torch.nn.Module, clips: VideoClips, batch: int, seed: int, sample: bool
) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    out = []
    with torch.no_grad():
        for b0 in range(0, len(clips), batch):
            video = collate_clips([clips[i] for i in range(b0, min(b0 + batch, len(clips)))])["video"]
            out.append(vae.encode(video, generator=g, sample=sample))
    return torch.cat(out)


@pytest.mark.parametrize("sample", [False, True])
def test_the_file_holds_what_encoding_each_clips_pixels_gives(
    tiny_h5: Path, tiny_vae: Path, tmp_path: Path, sample: bool
) -> None:
    out = tmp_path / "lat.h5"
    cfg = EncodeConfig(vae=str(tiny_vae), data=str(tiny_h5), out=str(out), clips=CLIPS, sample=sample,
                       batch_size=3, seed=5, device="cpu")  # fmt: skip
    summary = encode_latents(cfg)
    clips = VideoClips(tiny_h5, CLIPS)
    assert summary["clips"] == len(clips) == 33  # 11 overlapping clips per 30-frame episode
    vae = load_vae(tiny_vae, torch.device("cpu"))
    expect = _pixel_encode(vae, clips, 3, 5, sample)
    with h5py.File(out) as f:
        got = torch.from_numpy(f["latents"][...])
    torch.testing.assert_close(got, expect, atol=1e-5, rtol=1e-5)
    if sample:  # clips sharing frames still get their own draws
        mean = _pixel_encode(vae, clips, 3, 5, sample=False)
        assert (got - mean).abs().mean() > 1e-3


def test_a_cache_smaller_than_one_batch_evicts_and_encodes_the_same(tiny_h5: Path, tiny_vae: Path) -> None:
    vae = load_vae(tiny_vae, torch.device("cpu"))
    clips = VideoClips(tiny_h5, CLIPS)
    big, small = (FramePosteriors(vae, clips, torch.device("cpu"), max_bytes=m) for m in (2**30, 1))
    batches = [[clips.rows(i) for i in range(b0, b0 + 3)] for b0 in range(0, 12, 3)]
    with torch.no_grad():
        for rows in batches:
            a, b = big.encode(rows, sample=False), small.encode(rows, sample=False)
            torch.testing.assert_close(a, b)
            assert set(small._cache) == set(np.concatenate(rows).tolist())  # only the batch's rows stay
    assert len(big._cache) == len(set(np.concatenate([np.concatenate(r) for r in batches]).tolist()))
