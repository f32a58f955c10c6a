"""Does the tiny CPU pipeline learn? VAE reconstruction vs the mean frame, then trained vs untrained planner.

    python bench/bench_planner_learning.py --data mini.h5 [--vae-steps 450] [--planner-steps 600]

``mini.h5`` comes from the embedded benchmark:
    gevrm collect --scenes A --episodes 2 --out col && gevrm ingest calvin col/training --out mini.h5 --resize 64

1. VAE: trains `recipes/minicalvin/vae.yaml` twice for the same steps: as shipped, and with the
   settings it had before the collapse fix (``--set`` overrides below, the baseline). On held-out clips it
   prints the PSNR of the reconstruction, of the reconstruction from another clip's latents (a decoder
   that ignores its latents scores the same on both) and of the dataset's mean frame.
2. Planner: encodes the clips with the fixed VAE, trains `recipes/minicalvin/planner.yaml` for
   ``--planner-steps`` and for 1 step (the untrained baseline), generates goals from both with the same
   seed and scores them with `gevrm metrics --metrics psnr,ssim` (condition frames excluded).
All runs go through the `gevrm` CLI, so each line printed is a command to reproduce.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from gevrm_cli.train.clips import ClipsConfig, VideoClips
from gevrm_cli.train.vae import load_vae

GEVRM = [sys.executable, "-m", "gevrm_cli"]
BEFORE_FIX = [  # the recipe's settings before the collapse fix
    "model.spatial.scaling_factor=0.18215",
    "loss.spatial_weight=0.0",
    "loss.latent_weight=0.0",
    "logvar_init=null",
    "train.lr=5.0e-4",
]


def gevrm(*args: str) -> dict:
    cmd = [*GEVRM, *args, "--json"]
    print("$ gevrm " + " ".join(args), flush=True)
    t0 = time.time()
    res = subprocess.run(cmd, check=True, capture_output=True, text=True)
    print(f"  ({time.time() - t0:.0f} s)", flush=True)
    try:
        return json.loads(res.stdout)
    except json.JSONDecodeError:
        return {}


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR of pixels in [-1, 1] (peak 1 after mapping to [0, 1])."""
    mse = ((a.clamp(-1, 1) - b) / 2).pow(2).mean().item()
    return 10 * math.log10(1.0 / mse)


def vae_scores(run: Path, data: str, frames: int) -> dict[str, float]:
    clips = VideoClips(data, ClipsConfig(frames=frames, size=64, source="episodes", stride=4))
    every = [clips[i]["video"] for i in range(0, len(clips), 3)]
    mean_frame = torch.stack(every).mean(dim=(0, 2))[None, :, None]  # (1, 3, 1, H, W)
    ev = torch.stack([clips[i]["video"] for i in range(0, len(clips), max(1, len(clips) // 12))][:12])
    vae = load_vae(str(run))
    with torch.no_grad():
        z = vae.encode(ev, sample=False)
        rec = vae.decode(z, frames)
        rec_other = vae.decode(z.roll(1, dims=0), frames)
        # the planner generates the latents after the condition frames' (5 frames -> 2 latents): does the
        # decoder use them? Swap them with another clip's; a decoder that ignores them barely changes.
        z_swap = torch.cat([z[:, :, :2], z.roll(1, dims=0)[:, :, 2:]], dim=2)
        rec_swap = vae.decode(z_swap, frames)
    return {
        "future_recon": psnr(rec[:, :, 5:], ev[:, :, 5:]),
        "future_swapped_latents": psnr(rec_swap[:, :, 5:], ev[:, :, 5:]),
        "future_copy_last_cond": psnr(ev[:, :, 4:5].expand_as(ev[:, :, 5:]), ev[:, :, 5:]),
        "recon": psnr(rec, ev),
        "recon_other_latents": psnr(rec_other, ev),
        "mean_frame": psnr(mean_frame.expand_as(ev), ev),
        "latent_std": float(z.std()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--vae-steps", type=int, default=450)
    p.add_argument("--planner-steps", type=int, default=600)
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--skip-baseline", action="store_true", help="Skip the before-fix VAE run.")
    p.add_argument("--vae-set", action="append", default=[], help="Extra --set for the fixed VAE run.")
    p.add_argument("--work", default=None, help="Folder for the runs (default: a temp folder).")
    a = p.parse_args()
    work = Path(a.work or tempfile.mkdtemp(prefix="bench_planner_learning_"))
    work.mkdir(parents=True, exist_ok=True)
    common = ["--recipe", "recipes/minicalvin/vae.yaml", "--data", a.data, "--steps", str(a.vae_steps)]
    common += ["--device", "cpu", "--overwrite"]
    runs = {"fixed": a.vae_set} if a.skip_baseline else {"before_fix": BEFORE_FIX, "fixed": a.vae_set}
    scores = {}
    for name, sets in runs.items():
        t0 = time.time()
        gevrm("train", "vae", *common, "--out", str(work / f"vae_{name}"), *[f"--set={s}" for s in sets])
        scores[name] = {**vae_scores(work / f"vae_{name}", a.data, 9), "train_s": time.time() - t0}
    print("\nVAE (held-out clips, 9 frames, 64 px; PSNR in dB)")
    for name, s in scores.items():
        print(
            f"  {name:10s} recon {s['recon']:6.2f}  other-clip latents {s['recon_other_latents']:6.2f}  "
            f"mean frame {s['mean_frame']:6.2f}  gain over mean frame {s['recon'] - s['mean_frame']:+.2f}  "
            f"latent std {s['latent_std']:.2f}  ({s['train_s']:.0f} s)"
        )
        print(
            f"  {'':10s} frames 5-8: recon {s['future_recon']:6.2f}  with another clip's latents 2+ "
            f"{s['future_swapped_latents']:6.2f}  copy of frame 4 {s['future_copy_last_cond']:6.2f}"
        )
    vae = str(work / "vae_fixed")
    lat = str(work / "latents.h5")
    gevrm("encode", "--vae", vae, "--data", a.data, "--out", lat, "--overwrite", "--device", "cpu",
          "--set", "clips.frames=17", "--set", "clips.size=64", "--set", "clips.stride=2")  # fmt: skip
    metrics = {}
    for name, steps in (("untrained", 1), ("trained", a.planner_steps)):
        run = str(work / f"planner_{name}")
        gevrm("train", "planner", "--recipe", "recipes/minicalvin/planner.yaml", "--data", lat,
              "--out", run, "--steps", str(steps), "--device", "cpu", "--overwrite")  # fmt: skip
        gen = str(work / f"gen_{name}.h5")
        gevrm("generate", "--planner", run, "--data", a.data, "--out", gen, "--max-samples", str(a.samples),
              "--device", "cpu", "--overwrite", "--seed", "0")  # fmt: skip
        metrics[name] = gevrm("metrics", gen, "--metrics", "ssim,psnr")
    print("\nPlanner goals vs ground truth (gevrm metrics, condition frames excluded)")
    means = {
        name: {k: v["mean"] for k, v in m.get("metrics", m).items() if isinstance(v, dict) and "mean" in v}
        for name, m in metrics.items()
    }
    for name, m in means.items():
        print(f"  {name:10s} " + "  ".join(f"{k} {v:.4f}" for k, v in sorted(m.items())))
    if len(means) == 2:
        u, t = means["untrained"], means["trained"]
        print(
            f"  trained - untrained: PSNR {t['psnr'] - u['psnr']:+.2f} dB, SSIM {t['ssim'] - u['ssim']:+.4f}"
        )


if __name__ == "__main__":
    main()
