"""Planner speed: sampling latency vs Euler steps (GEVRM paper, Table 6 layout) and training samples/s.

    python bench/bench_planner.py [--preset tiny|small|XL/2] [--size 32] [--frames 17] [--device cpu]

1. Sampling: one goal clip (5 condition frames + the rest generated) at 50/40/30/20/10 steps, CFG on,
   batch 1; the ratio column is the time relative to 50 steps, measured in the same run.
2. Training throughput per stage: a VAE step, a planner step that VAE-encodes its clip, the same
   step on pre-encoded latents (the `gevrm encode` path; ratio vs encoding every step), and the common
   Trainer around a planner step vs a bare optimizer loop (trainer overhead).
3. `gevrm encode` throughput: overlapping clips (17 frames 4 rows apart, stride 2: the demo's) encoded
   pixels-per-clip vs with each row's spatial posterior cached (`FramePosteriors`), same latents.
Weights are random (same compute as trained ones). Paper Table 6 (STDiT3-XL/2, GPU, 50 steps): 0.598 s.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch

from gevrm_cli.models.planner import Planner, PlannerConfig
from gevrm_cli.models.stdit import STDiTConfig
from gevrm_cli.models.text import HashTextConfig
from gevrm_cli.models.vae3d import VideoVAEConfig
from gevrm_cli.train.config import TrainConfig
from gevrm_cli.train.trainer import train
from gevrm_cli.train.vae import TrainableVAE

PAPER_TABLE6 = {50: 0.598, 40: 0.501, 30: 0.379, 20: 0.260, 10: 0.135}


def build(preset: str, device: str) -> Planner:
    if preset in ("tiny", "small"):
        stdit = STDiTConfig.from_preset(preset)
        text = HashTextConfig(dim=stdit.caption_channels, max_length=stdit.model_max_length)
        cfg = PlannerConfig.tiny(stdit=stdit)
        cfg = PlannerConfig(vae=cfg.vae, stdit=stdit, text=type(cfg.text)(kind="hash", hash=text))
    else:
        cfg = PlannerConfig(
            vae=VideoVAEConfig.opensora_v1_2(),
            stdit=STDiTConfig.from_preset(preset),
            text=PlannerConfig.tiny().text.__class__(
                kind="hash", hash=HashTextConfig(dim=4096, max_length=300)
            ),
        )
    return Planner(cfg).to(device).eval()


def timed(fn, repeat: int) -> float:
    fn()  # warm-up
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_sampling(planner: Planner, size: int, frames: int, repeat: int) -> None:
    obs = torch.randint(0, 255, (1, 5, size, size, 3), dtype=torch.uint8)
    print(f"\n## Sampling latency ({frames} frames at {size}x{size}, 5 condition frames, CFG 7, batch 1)")
    print("| Sampling steps | Infer. time [s] | ratio vs 50 | paper [s] |")
    print("|---|---|---|---|")
    base = None
    for steps in (50, 40, 30, 20, 10):
        g = torch.Generator(planner.device).manual_seed(0)
        t = timed(
            lambda s=steps, g=g: planner.generate(
                obs, ["open the drawer"], frames, steps=s, cfg_scale=7.0, generator=g
            ),
            repeat,
        )
        base = base or t
        print(f"| {steps} | {t:.3f} | {t / base:.2f} | {PAPER_TABLE6[steps]:.3f} |")


def bench_training(planner: Planner, size: int, frames: int, batch: int, steps: int) -> None:
    dev = planner.device
    video = torch.rand(batch, 3, frames, size, size, device=dev) * 2 - 1
    texts = ["open the drawer"] * batch
    print(f"\n## Training throughput (batch {batch}, {frames} frames at {size}x{size})")
    print("| stage | samples/s | ratio |")
    print("|---|---|---|")

    vae = TrainableVAE(planner.cfg.vae).to(dev)
    opt_v = torch.optim.AdamW(vae.parameters(), lr=1e-4)

    def vae_step() -> None:
        out = vae(video)
        loss = (out["recon"] - video).abs().mean() + 1e-6 * out["kl"]
        opt_v.zero_grad()
        loss.backward()
        opt_v.step()

    t_vae = timed(lambda: [vae_step() for _ in range(steps)], 1) / steps
    print(f"| VAE (recon + KL) | {batch / t_vae:.2f} | - |")

    planner.train()
    opt = torch.optim.AdamW([p for p in planner.stdit.parameters() if p.requires_grad], lr=1e-4, eps=1e-15)
    with torch.no_grad():
        latents = planner.vae.encode(video)

    def dit_step(pre: bool) -> None:
        if pre:
            loss, _ = planner.training_loss(None, texts, latents=latents)
        else:
            with torch.no_grad():
                z = planner.vae.encode(video)
            loss, _ = planner.training_loss(None, texts, latents=z)
        opt.zero_grad()
        loss.backward()
        opt.step()

    t_enc = timed(lambda: [dit_step(False) for _ in range(steps)], 1) / steps
    t_pre = timed(lambda: [dit_step(True) for _ in range(steps)], 1) / steps
    print(f"| planner, VAE-encode each step | {batch / t_enc:.2f} | 1.00 |")
    print(f"| planner, pre-encoded latents | {batch / t_pre:.2f} | {t_enc / t_pre:.2f} |")

    class Latents(torch.utils.data.Dataset):
        def __len__(self) -> int:
            return 10**6

        def __getitem__(self, i: int) -> torch.Tensor:
            return latents[0].cpu()

    def loss_fn(model: Planner, z: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        loss, _ = model.training_loss(None, ["open the drawer"] * z.shape[0], latents=z)
        return loss, {}

    with tempfile.TemporaryDirectory() as d:
        n = 2 * steps  # the second log row times the second half (after warm-up), without the final save
        cfg = TrainConfig(
            steps=n,
            batch_size=batch,
            lr=1e-4,
            ema_decay=0.99,
            warmup_steps=0,
            device=str(dev),
            out=d,
            log_every=steps,
        )
        res = train(planner, loss_fn, Latents(), cfg)
    sps = res.history[-1]["samples_per_s"]
    print(
        f"| Trainer (EMA, grad clip, logging) around the pre-encoded step | {sps:.2f} | {sps / (batch / t_pre):.2f} of bare |"
    )


def bench_encode(planner: Planner, size: int, frames: int, clips_n: int) -> None:
    import numpy as np

    from gevrm_cli.data.writer import DatasetWriter
    from gevrm_cli.train.clips import ClipsConfig, VideoClips
    from gevrm_cli.train.encode import FramePosteriors
    from gevrm_cli.train.vae import collate_clips

    vae, dev = planner.vae, planner.device
    interval, stride = 4, 2
    rows = (frames - 1) * interval + stride * clips_n
    with tempfile.TemporaryDirectory() as d:
        w = DatasetWriter(f"{d}/b.h5", source_format="calvin", fps=30, codec="none", action_space={})
        rgb = np.random.default_rng(0).integers(0, 255, (rows, size, size, 3), dtype=np.uint8)
        w.add_episode(
            {"rel_actions": np.zeros((rows, 7), np.float32)}, {"rgb_static": rgb}, source="e", scene="A"
        )
        w.add_lang(episode=0, start=0, end=rows, ann="open the drawer", task="open_drawer")
        clips = VideoClips(
            w.finalize(), ClipsConfig(frames=frames, size=size, stride=stride, frame_interval=interval)
        )
        n = min(clips_n, len(clips))
        with torch.no_grad():
            t0 = time.perf_counter()
            for b0 in range(0, n, 4):
                vae.encode(collate_clips([clips[i] for i in range(b0, min(b0 + 4, n))])["video"].to(dev))
            t_pix = time.perf_counter() - t0
            cache = FramePosteriors(vae, clips, dev)
            t0 = time.perf_counter()
            for b0 in range(0, n, 4):
                cache.encode([clips.rows(i) for i in range(b0, min(b0 + 4, n))])
            t_cache = time.perf_counter() - t0
    print(
        f"\n## `gevrm encode` ({n} clips of {frames} frames {interval} rows apart, stride {stride}, {size}x{size})"
    )
    print("| path | clips/s | ratio |")
    print("| --- | --- | --- |")
    print(f"| encode each clip's pixels | {n / t_pix:.1f} | 1.00 |")
    print(f"| cached frame posteriors (gevrm encode) | {n / t_cache:.1f} | {t_pix / t_cache:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny", choices=["tiny", "small", "base", "XL/2"])
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--frames", type=int, default=17)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--train-steps", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--encode-clips", type=int, default=200)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    planner = build(a.preset, a.device)
    n = sum(p.numel() for p in planner.stdit.parameters())
    print(f"# bench_planner: STDiT3 {a.preset} ({n / 1e6:.1f} M params) on {a.device}, {a.threads} threads")
    bench_sampling(planner, a.size, a.frames, a.repeat)
    bench_training(planner, a.size, a.frames, a.batch, a.train_steps)
    bench_encode(planner, a.size, a.frames, a.encode_clips)


if __name__ == "__main__":
    main()
