"""Held-out action error of the goal-guided policy at every checkpoint (`gevrm train policy
--val-data X.h5`): a cheap learning signal beside the closed-loop success it predicts only roughly.

A fixed, evenly spread set of samples of the held-out file (no augmentation, the recipe's goals) is
sampled with temperature 0, the evaluation setting, and the first predicted action is compared with
the recorded one: mean absolute error of the arm dimensions (CALVIN scale, 1 = 2 cm / 0.05 rad),
the same error of always predicting the held-out mean action (the bar to beat), and how often the
gripper command has the recorded sign. Rows go to metrics.jsonl as ``val_*`` at the checkpoint step.
"""

from __future__ import annotations

from typing import Any

import torch

from gevrm_cli.train.clips import evenly_spaced


def heldout_batch(ds: Any, samples: int) -> dict[str, torch.Tensor]:
    """Up to ``samples`` evenly spread samples of the held-out ``PolicyDataset`` ``ds`` as one batch
    (build it with fixed goals and augmentation off)."""
    idx = evenly_spaced(len(ds), min(samples, len(ds)))
    items = [ds[int(i)] for i in idx]
    batch = {k: torch.stack([it[k] for it in items]) for k in ("obs", "goal", "actions")}
    for key in ("lowdim", "wrist"):
        if key in items[0]:
            batch[key] = torch.stack([it[key] for it in items])
    return batch


@torch.no_grad()
def action_error(model: Any, batch: dict[str, torch.Tensor], chunk: int = 64) -> dict[str, float]:
    """First-action error of ``model`` on ``batch`` (see module docstring), sampled at temperature 0."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    firsts = []
    for s in range(0, len(batch["actions"]), chunk):
        sl = slice(s, s + chunk)
        obs = goal = None
        if batch["obs"].numel():
            obs = batch["obs"][sl].to(device).float() / 255.0
            goal = batch["goal"][sl].to(device).float() / 255.0
        low = batch["lowdim"][sl].to(device) if "lowdim" in batch else None
        kwargs: dict[str, Any] = {"lowdim": low, "generator": torch.Generator(device).manual_seed(0)}
        if "wrist" in batch:
            kwargs["wrist"] = batch["wrist"][sl].to(device).float() / 255.0
        if model.config.kind == "diffusion":
            kwargs["temperature"] = 0.0
        firsts.append(model.sample(obs, goal, **kwargs)[:, 0].float().cpu())
    model.train(was_training)
    pred = torch.cat(firsts)
    true = batch["actions"][:, 0].float()
    arm = slice(0, min(6, true.shape[1]))
    out = {
        "val_arm_mae": float((pred[:, arm] - true[:, arm]).abs().mean()),
        "val_arm_mae_mean_action": float((true[:, arm] - true[:, arm].mean(0)).abs().mean()),
        "val_samples": float(len(true)),
    }
    gi = model.config.gripper_index
    if gi is not None and gi < true.shape[1]:
        thr = model.config.gripper_threshold
        out["val_gripper_acc"] = float(((pred[:, gi] >= thr) == (true[:, gi] >= thr)).float().mean())
    return out


__all__ = ["action_error", "heldout_batch"]
