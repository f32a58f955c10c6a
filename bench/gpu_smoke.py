"""GPU smoke test at paper scale (issue 27): one prepared run, random weights, no downloads.

    bash bench/gpu_smoke.sh                      # a GPU machine: <= 8 minutes
    bash bench/gpu_smoke.sh --tiny               # the same code on CPU with tiny shapes (< ~1 minute)
    bash bench/gpu_smoke.sh --json smoke.json    # also write the figures as JSON

1. A bf16 training step of STDiT3-XL/2 at 256 px / 51 frames (15 latents) with activation
   checkpointing, batch 6 (the recipe's per-GPU batch), on pre-encoded latents and random caption
   embeddings of T5's width (4096 x 300 tokens), AdamW: step time and peak memory, beside
   `gevrm train planner --dry-run`'s estimate of the same step (no EMA, one process).
2. Planner sampling latency, 50 vs 10 rectified-flow steps (paper Table 6: 0.598 s / 0.135 s), bf16,
   one goal clip of 51 frames from 5 condition frames, CFG 7, the whole planner (VAE included).
3. Policy latency per control step (paper Table 7): DP with 4-action chunks executing 1 (one
   sample per step) or 4 (one sample per 4 steps) open loop, and the MLP head; batch 1, 200 px, bf16.
Every line names the device it ran on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from gevrm_cli.models.planner import Planner, PlannerConfig, TextConfig, build_text_encoder
from gevrm_cli.models.stdit import STDiTConfig
from gevrm_cli.models.text import HashTextConfig
from gevrm_cli.models.vae3d import VideoVAEConfig
from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig
from gevrm_cli.policies.gevrm.factory import build_policy_model
from gevrm_cli.train.activations import stdit_activations
from gevrm_cli.train.dry_run import count_params

PAPER_TABLE6 = {50: 0.598, 10: 0.135}
PAPER_TABLE7 = {"DP, 1 of 4 open loop": 0.077, "DP, 4 of 4 open loop": 0.020, "MLP": 0.019}
GIB = 1024**3


@dataclasses.dataclass(frozen=True)
class Shapes:
    paper: bool  # the paper's VAE, masks and policy (else tiny CPU ones)
    stdit: str
    frames: int
    size: int
    batch: int
    caption: tuple[int, int]  # (tokens, width)
    image: int
    train_steps: int
    repeats: int
    warmup: bool


FULL = Shapes(
    True,
    "XL/2",
    frames=51,
    size=256,
    batch=6,
    caption=(300, 4096),
    image=200,
    train_steps=3,
    repeats=3,
    warmup=True,
)
TINY = Shapes(
    False,
    "tiny",
    frames=17,
    size=32,
    batch=2,
    caption=(16, 32),
    image=32,
    train_steps=1,
    repeats=1,
    warmup=False,
)


def planner_config(s: Shapes) -> PlannerConfig:
    tokens, width = s.caption
    text = TextConfig(kind="hash", hash=HashTextConfig(dim=width, max_length=tokens))
    stdit = dataclasses.replace(
        STDiTConfig.from_preset(s.stdit), grad_checkpoint=True, freeze_y_embedder=True
    )
    stdit = dataclasses.replace(stdit, caption_channels=width, model_max_length=tokens)
    vae = VideoVAEConfig.opensora_v1_2() if s.paper else VideoVAEConfig.tiny()
    base = PlannerConfig.tiny()  # tiny masks; the paper's at full size
    masks = PlannerConfig().masks if s.paper else base.masks
    return PlannerConfig(vae=vae, stdit=stdit, text=text, masks=masks)


def policy_config(kind: str, s: Shapes) -> PolicyModelConfig:
    cfg = PolicyModelConfig(kind=kind, image_size=s.image, horizon=4)  # ResNet-34 x 2, 3000 prototypes
    if not s.paper:
        small = dataclasses.replace(cfg.encoder, depths=(1, 1), base_width=8)
        cfg = dataclasses.replace(
            cfg, encoder=small, alignment=dataclasses.replace(cfg.alignment, num_prototypes=16)
        )
    return cfg


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], Any], device: torch.device, repeats: int, warmup: bool = True) -> float:
    """Median wall time of ``repeats`` calls (after one warm-up call: kernel selection, allocator)."""
    if warmup:
        fn()
        sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def train_step(planner: Planner, s: Shapes, device: torch.device) -> dict[str, Any]:
    """bf16 autocast training steps of the STDiT on random latents and caption embeddings."""
    planner.train()
    c, t, h, w = planner.vae.latent_shape(s.frames, s.size, s.size)
    tokens, width = s.caption
    g = torch.Generator(device).manual_seed(0)
    x0 = torch.randn(s.batch, c, t, h, w, device=device, generator=g)
    y = torch.randn(s.batch, tokens, width, device=device, generator=g)
    y_mask = torch.ones(s.batch, tokens, dtype=torch.bool, device=device)
    params = [p for p in planner.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, eps=1e-15)

    def step() -> None:
        with torch.autocast(device.type, dtype=torch.bfloat16):
            loss, _ = planner.training_loss(None, None, latents=x0, text=(y, y_mask), fps=30.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()  # warm-up: allocates Adam's state, picks kernels
    sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    t0 = time.perf_counter()
    for _ in range(s.train_steps):
        step()
    sync(device)
    dt = (time.perf_counter() - t0) / s.train_steps
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None
    act = stdit_activations(planner.cfg.stdit, s.batch, (c, t, h, w), tokens, 2, "bf16")
    p = count_params(planner)
    # the dry run's per-GPU figure without EMA and DDP: weights + grads + Adam + checkpointed activations
    estimate = p.state_bytes + 12 * p.trainable + (act.checkpointed or act.saved)
    planner.zero_grad(set_to_none=True)  # Adam's state goes with ``opt`` when this returns
    return {
        "step_s": dt,
        "samples_per_s": s.batch / dt,
        "peak_bytes": peak,
        "estimate_bytes": estimate,
        "latents": f"{s.batch}x{c}x{t}x{h}x{w}",
    }


def sampling(planner: Planner, s: Shapes, device: torch.device) -> dict[int, float]:
    planner.eval()
    planner.inference_dtype = torch.bfloat16  # the paper's Table 6 samples in bf16
    obs = torch.randint(0, 255, (1, 5, s.size, s.size, 3), dtype=torch.uint8)
    out = {}
    for steps in (50, 10):
        g = torch.Generator(device).manual_seed(0)

        def plan(steps: int = steps, g: torch.Generator = g) -> None:
            with torch.autocast(device.type, dtype=torch.bfloat16):
                planner.generate(obs, ["open the drawer"], s.frames, steps=steps, cfg_scale=7.0, generator=g)

        out[steps] = timed(plan, device, s.repeats, s.warmup)
    return out


def policy_latency(s: Shapes, device: torch.device) -> dict[str, float]:
    obs = torch.rand(1, 3, s.image, s.image, device=device)
    goal = torch.rand(1, 3, s.image, s.image, device=device)
    out = {}
    for kind in ("diffusion", "mlp"):
        torch.manual_seed(0)
        model = build_policy_model(policy_config(kind, s)).to(device).eval()
        model.inference_dtype = torch.bfloat16

        def act(model: torch.nn.Module = model) -> None:
            with torch.autocast(device.type, dtype=torch.bfloat16):
                model.sample(obs, goal)

        t = timed(act, device, 5 * s.repeats, s.warmup)
        if kind == "diffusion":
            out["DP, 1 of 4 open loop"] = t  # a new chunk every control step
            out["DP, 4 of 4 open loop"] = t / 4  # one chunk per 4 control steps
        else:
            out["MLP"] = t
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="CPU, tiny shapes: checks the code path in ~1 minute")
    ap.add_argument("--device", default=None, help="default: cuda when available (cpu with --tiny)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    a = ap.parse_args(argv)
    s = TINY if a.tiny else FULL
    device = torch.device(a.device or ("cpu" if a.tiny or not torch.cuda.is_available() else "cuda"))
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    if a.tiny:
        torch.set_num_threads(1)  # shared CI cores: more threads than cores only slows tiny ops down
    name = device_name(device)
    t_start = time.perf_counter()
    print(
        f"# gpu_smoke ({'tiny' if a.tiny else 'paper scale'}) on {name}, torch {torch.__version__}",
        flush=True,
    )

    torch.manual_seed(0)
    cfg = planner_config(s)
    text = build_text_encoder(cfg.text)  # on the CPU: its table is drawn from a CPU generator
    with torch.device(device):  # random init on the device: XL/2 + the VAE in seconds, not minutes
        planner = Planner(cfg, text_encoder=text)
    n = sum(p.numel() for p in planner.stdit.parameters())
    print(
        f"\n## 1. bf16 training step, STDiT3-{s.stdit} ({n / 1e6:,.1f} M params), grad checkpointing — {name}"
    )
    tr = train_step(planner, s, device)
    peak = f"{tr['peak_bytes'] / GIB:.2f} GiB" if tr["peak_bytes"] is not None else "n/a (CPU)"
    ratio = f" ({tr['estimate_bytes'] / tr['peak_bytes']:.2f} x measured)" if tr["peak_bytes"] else ""
    print(f"latents {tr['latents']}: {tr['step_s']:.3f} s/step, {tr['samples_per_s']:.2f} samples/s")
    print(f"peak memory {peak}; --dry-run estimate {tr['estimate_bytes'] / GIB:.2f} GiB{ratio}", flush=True)

    print(
        f"\n## 2. planner sampling latency (Table 6), {s.frames} frames at {s.size}px, CFG 7, bf16 — {name}"
    )
    sa = sampling(planner, s, device)
    print("| RF steps | time [s] | ratio vs 50 | paper [s] |\n|---|---|---|---|")
    for steps, t in sa.items():
        print(f"| {steps} | {t:.3f} | {t / sa[50]:.2f} | {PAPER_TABLE6[steps]:.3f} |", flush=True)
    del planner
    if device.type == "cuda":
        torch.cuda.empty_cache()

    print(f"\n## 3. policy latency per control step (Table 7), batch 1, {s.image}px, bf16 — {name}")
    po = policy_latency(s, device)
    print("| policy | time [s] | ratio vs DP 1 | paper [s] |\n|---|---|---|---|")
    for row, t in po.items():
        print(f"| {row} | {t:.4f} | {t / po['DP, 1 of 4 open loop']:.2f} | {PAPER_TABLE7[row]:.3f} |")
    total = time.perf_counter() - t_start
    print(f"\ntotal {total:.0f} s on {name}", flush=True)
    if a.json:
        a.json.write_text(
            json.dumps(
                {
                    "device": name,
                    "tiny": a.tiny,
                    "train": tr,
                    "table6_s": sa,
                    "table7_s": po,
                    "total_s": total,
                },
                indent=2,
            )
            + "\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
