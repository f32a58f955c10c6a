"""Regenerate ``parity.safetensors``: reference outputs of diffusers' AutoencoderKL and rotary_embedding_torch.

Run only when the reference libraries' behaviour is what we want to match again (e.g. after
deliberately changing the tiny architecture below), never to make a failing parity test pass:

    pip install --target /tmp/ref --no-deps diffusers==0.27.2 rotary-embedding-torch==0.5.3 einops beartype \
        huggingface_hub==0.23.4 importlib_metadata zipp regex filelock requests urllib3 idna certifi \
        charset_normalizer Pillow
    PYTHONPATH=. python tests/models/artifacts/make_parity.py /tmp/ref

Versions pinned as in Open-Sora v1.2 (opensora.md header table). Weights are random but every
parameter (GroupNorm affine included) is perturbed so nothing is at its identity init.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.append(sys.argv[1] if len(sys.argv) > 1 else "/tmp/ref")
from diffusers import AutoencoderKL
from rotary_embedding_torch import RotaryEmbedding

VAE_KW = dict(block_out_channels=(8, 8, 16, 16), layers_per_block=1, norm_num_groups=4)


def main() -> None:
    torch.manual_seed(0)
    vae = AutoencoderKL(
        in_channels=3, out_channels=3, down_block_types=["DownEncoderBlock2D"] * 4,
        up_block_types=["UpDecoderBlock2D"] * 4, latent_channels=4, act_fn="silu", **VAE_KW,
    ).eval()  # fmt: skip
    with torch.no_grad():
        for p in vae.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 24, 16, generator=g) * 2 - 1
    q = torch.randn(2, 3, 7, 72, generator=g)
    with torch.no_grad():
        post = vae.encode(x).latent_dist
        out = {
            "x": x, "mean": post.mean, "logvar": post.logvar, "decoded": vae.decode(post.mean).sample,
            "rope.q": q, "rope.out": RotaryEmbedding(dim=72).rotate_queries_or_keys(q),
        }  # fmt: skip
    out = {k: v.contiguous() for k, v in out.items()} | {
        f"vae.{k}": v.contiguous() for k, v in vae.state_dict().items()
    }
    path = Path(__file__).with_name("parity.safetensors")
    save_file(out, str(path), metadata={"diffusers": "0.27.2", "rotary_embedding_torch": "0.5.3"})
    print(f"wrote {path} ({path.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
