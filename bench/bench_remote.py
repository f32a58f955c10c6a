"""Remote-policy overhead: per-step latency over `gevrm serve`'s websocket vs the same policy in process.

CALVIN-sized observations (static 200 px + gripper 84 px + state vectors) go through the openpi protocol
on loopback. Two policies: ``random`` (nothing but the protocol cost) and a small untrained diffusion
policy (a learned forward, 20 denoising steps). Reported: median ms per step in process and over the
websocket, their ratio, and the added milliseconds.

    python bench/bench_remote.py --steps 50 --rounds 5
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np
import torch

from gevrm_cli.evaluation.policy_loader import RandomPolicy
from gevrm_cli.evaluation.remote import RemotePolicy
from gevrm_cli.evaluation.server import PolicyServer


class SmallDiffusion:
    """A small goal-guided diffusion policy with a fixed goal image (weights: torch.manual_seed(0))."""

    def __init__(self) -> None:
        from gevrm_cli.models.alignment import AlignmentConfig
        from gevrm_cli.models.resnet import ResNetConfig
        from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig
        from gevrm_cli.policies.gevrm.modeling import DiffusionPolicy

        torch.manual_seed(0)
        cfg = PolicyModelConfig(
            encoder=ResNetConfig(depths=(1, 1), base_width=16),
            alignment=AlignmentConfig(num_prototypes=8),
            image_size=64,
        )
        self.model = DiffusionPolicy(cfg).eval()
        self.goal = torch.full((1, 3, 64, 64), 0.5)
        self.gen = torch.Generator().manual_seed(0)

    def seed(self, seed: int) -> None:
        self.gen = torch.Generator().manual_seed(seed)

    def reset(self) -> None:
        pass

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        from gevrm_cli.policies.gevrm.networks import preprocess_images

        x = preprocess_images(torch.from_numpy(obs["rgb_obs"]["rgb_static"])[None], 64)
        chunk = self.model.sample(x, self.goal, generator=self.gen)
        return chunk[0, 0].double().numpy()


def observation(rng: np.random.Generator) -> dict[str, Any]:
    return {
        "rgb_obs": {
            "rgb_static": rng.integers(0, 256, (200, 200, 3), dtype=np.uint8),
            "rgb_gripper": rng.integers(0, 256, (84, 84, 3), dtype=np.uint8),
        },
        "robot_obs": rng.normal(size=15),
        "scene_obs": rng.normal(size=24),
    }


def round_ms(policy: Any, obs: list[dict[str, Any]], steps: int) -> float:
    """Median ms per step over ``steps`` calls."""
    times = []
    for i in range(steps):
        t0 = time.perf_counter()
        policy.step(obs[i % len(obs)], "open the drawer")
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=50, help="Steps per round (random; diffusion: a fifth).")
    ap.add_argument("--rounds", type=int, default=5, help="Interleaved rounds; the best round is reported.")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    obs = [observation(rng) for _ in range(8)]
    print(f"static 200 px + gripper 84 px + robot/scene state over loopback; best of {args.rounds} rounds")
    for name, make, steps in (
        ("random", RandomPolicy, args.steps),
        ("small diffusion", SmallDiffusion, max(args.steps // 5, 5)),
    ):
        with PolicyServer(make, port=0) as server:
            local, client = make(), RemotePolicy(server.url)
            for p in (local, client):
                p.seed(0)
                p.reset()
                round_ms(p, obs, 3)  # warm-up: connection, allocator, first forward
            rounds = [(round_ms(local, obs, steps), round_ms(client, obs, steps)) for _ in range(args.rounds)]
            client.close()
        lo, rem = min(r[0] for r in rounds), min(r[1] for r in rounds)
        print(
            f"{name:>16}: in process {lo:8.3f} ms/step   websocket {rem:8.3f} ms/step   "
            f"ratio {rem / lo:8.2f}x   added {rem - lo:6.3f} ms"
        )


if __name__ == "__main__":
    main()
