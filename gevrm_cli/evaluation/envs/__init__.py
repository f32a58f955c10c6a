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

    def reset_to(self, condition: dict[str, Any]) -> dict[str, Any]: ...

    def step(self, action: np.ndarray) -> dict[str, Any]: ...

    def start_subtask(self) -> None: ...

    def solved(self, task: str) -> bool: ...

    def describe(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


def make_env(cfg: Any) -> EvalEnv:
    """The EvalEnv ``cfg.env`` names (``cfg``: an `evaluation.config.EvalConfig`)."""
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
