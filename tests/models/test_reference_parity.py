"""Parity with the reference libraries Open-Sora v1.2 builds on, from saved golden outputs.

``artifacts/parity.safetensors`` holds random diffusers-0.27.2 ``AutoencoderKL`` weights (diffusers
names) with its posterior/decoder outputs, and rotary_embedding_torch-0.5.3 RoPE outputs; regenerate
with ``artifacts/make_parity.py`` (its docstring says when that is legitimate).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from gevrm_cli.models.stdit import RotaryEmbedding
from gevrm_cli.models.vae2d import AutoencoderKL, VAE2DConfig

torch.set_num_threads(1)
REF = load_file(str(Path(__file__).with_name("artifacts") / "parity.safetensors"))


def test_autoencoder_kl_matches_diffusers() -> None:
    vae = AutoencoderKL(VAE2DConfig(block_out_channels=(8, 8, 16, 16), layers_per_block=1, norm_num_groups=4))
    vae.load_state_dict({k[4:]: v for k, v in REF.items() if k.startswith("vae.")}, strict=True)
    with torch.no_grad():
        post = vae.eval().encode(REF["x"])
        torch.testing.assert_close(post.mean, REF["mean"], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(post.logvar, REF["logvar"], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(vae.decode(REF["mean"]), REF["decoded"], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_rope_matches_rotary_embedding_torch(dtype: torch.dtype) -> None:
    out = RotaryEmbedding(72).rotate(REF["rope.q"].to(dtype))
    tol = dict(rtol=0, atol=1e-5) if dtype == torch.float32 else dict(rtol=2e-2, atol=2e-2)
    torch.testing.assert_close(out.float(), REF["rope.out"], **tol)
