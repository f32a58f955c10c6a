"""The environments a closed-loop evaluation runs in, behind one small interface (`EvalEnv`).

* `builtin`: gevrm's pybullet mimic of CALVIN's tabletop (`sim.env.TabletopEnv` + `sim.tasks` oracle).
* `calvin`: the real calvin_env, in process or out of process via `calvin_server` (its own Python).
* ``--env module:factory``: ``factory(cfg) -> EvalEnv``, resolved with one importlib call.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from gevrm_cli.errors import ConfigError


class EvalEnv(Protocol):
    """What the rollout needs from an environment (builtin pybullet or the real calvin_env)."""

    raw: Any  # handed to a privileged policy's bind(env, task)

    # a plug-in env may leave out ``edit`` (robot-init and object-swap then refuse it in one line)
    def reset_to(self, condition: dict[str, Any], edit: Any = None) -> dict[str, Any]: ...

    def step(self, action: np.ndarray) -> dict[str, Any]: ...

    def start_subtask(self) -> None: ...

    def solved(self, task: str) -> bool: ...

    def describe(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


def egl_device(device: str) -> int | None:
    """The GPU this process renders on with EGL: its policy's CUDA device (cuda:LOCAL_RANK under
    torchrun), or, for a CPU policy, GPU LOCAL_RANK mod the count; None without CUDA.

    EGL numbers the machine's physical GPUs, so an index under CUDA_VISIBLE_DEVICES is mapped back to
    the physical one it names. That EGL and CUDA order GPUs alike holds on the usual NVIDIA-only
    servers (calvin_env checks it with its EGL_options probe); set EGL_VISIBLE_DEVICES to override.
    """
    import os

    import torch

    from gevrm_cli.utils import env_local_rank, resolve_device

    if not torch.cuda.is_available():
        return None
    if device.startswith("cuda") or device == "auto":
        idx = resolve_device(device, field="device").index or 0
    else:
        idx = env_local_rank() % torch.cuda.device_count()
    visible = [v.strip() for v in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if v.strip()]
    if idx < len(visible) and visible[idx].isdigit():
        return int(visible[idx])
    return idx


def set_egl_device(device: str) -> str | None:
    """Point pybullet's EGL renderer (calvin_env's too: a server inherits the environment) at this
    process's GPU, so ranks and workers do not all render on GPU 0. A value already set wins."""
    import os

    if "EGL_VISIBLE_DEVICES" not in os.environ:
        idx = egl_device(device)
        if idx is None:
            return None
        os.environ["EGL_VISIBLE_DEVICES"] = str(idx)
    return os.environ["EGL_VISIBLE_DEVICES"]


def make_env(cfg: Any) -> EvalEnv:
    """The EvalEnv ``cfg.env`` names (``cfg``: an `evaluation.config.EvalConfig`)."""
    if getattr(cfg, "renderer", None) == "egl":
        set_egl_device(str(cfg.device))
    if ":" in cfg.env:  # a plug-in env: one importlib call, like --policy module:Class
        import importlib

        module_name, _, attr = cfg.env.partition(":")
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as e:
            raise ConfigError("env", cfg.env, f"cannot load the env factory: {e}") from None
        return factory(cfg)
    if cfg.env == "calvin":
        from gevrm_cli.evaluation.envs.calvin import make_calvin_env

        return make_calvin_env(cfg)
    from gevrm_cli.evaluation.envs.builtin import BuiltinEvalEnv

    return BuiltinEvalEnv(
        cfg.scene, cfg.static_size, cfg.gripper_size, cfg.renderer, cfg.seed, bool(cfg.button_bug)
    )
