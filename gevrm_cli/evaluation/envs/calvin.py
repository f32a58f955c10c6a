"""``--env calvin``: the real ``calvin_env`` as an EvalEnv, in process or out of process in its own Python.

When ``calvin_env`` imports here it runs in process (`CalvinInProcessEnv`); with ``--calvin-python PATH``
`calvin_server` is started under that interpreter and spoken to over stdin/stdout pipes
(`CalvinSubprocessEnv`). Initial states come from `sequences.calvin_scene_state` (CALVIN's
``get_env_state_for_initial_condition``, scene D), so the chain protocol is CALVIN's exactly.
``--renderer`` and the camera sizes are applied to calvin_env's config.

    gevrm eval --env calvin --calvin-root ~/calvin/dataset/task_ABC_D/validation --policy mypkg:Policy
    gevrm eval --env calvin --calvin-root ~/calvin/dataset/task_D_D \\
        --calvin-python ~/calvin/.venv/bin/python --policy mypkg:Policy
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.errors import ConfigError, GevrmError, MissingPackageError
from gevrm_cli.evaluation.envs.calvin_server import (
    EVAL_SCENE,
    CalvinCore,
    find_split,
    one_line,
    recv_message,
    send_message,
    unflatten_obs,
)

SERVER = Path(__file__).resolve().with_name("calvin_server.py")  # run as a script under --calvin-python
INSTALL_HINT = (
    "git clone --recurse-submodules https://github.com/mees/calvin_env && pip install -e calvin_env "
    "(into this Python), or point --calvin-python at a Python where `import calvin_env` works"
)


def render_fingerprint(obs: dict[str, Any]) -> dict[str, Any]:
    """Hash and mean colour of chain 0's first clean static frame, as the builtin env records it."""
    import hashlib

    img = obs.get("rgb_obs", {}).get("rgb_static")
    if img is None:
        return {"frame": None, "reason": "no static camera (--static-size 0)"}
    return {
        "frame": f"chain 0 start, static camera, {img.shape[1]}x{img.shape[0]}",
        "sha256": hashlib.sha256(np.ascontiguousarray(img).tobytes()).hexdigest()[:16],
        "mean_rgb": [round(float(v), 3) for v in img.reshape(-1, 3).mean(axis=0)],
    }


class _CalvinEvalEnv:
    """The EvalEnv half shared by both modes: CALVIN's initial states and the render fingerprint."""

    def _reset_state(self, robot_obs: np.ndarray, scene_obs: np.ndarray) -> dict[str, Any]:
        raise NotImplementedError

    def reset_to(self, condition: dict[str, Any], edit: Any = None) -> dict[str, Any]:
        """CALVIN's start state of ``condition``, changed by ``edit(robot_obs, scene_obs)`` if given:
        calvin_env's ``reset(robot_obs=, scene_obs=)`` takes any joints and block poses."""
        from gevrm_cli.evaluation.sequences import calvin_scene_state

        robot_obs, scene_obs = calvin_scene_state(condition)
        if edit is not None:
            robot_obs, scene_obs = edit(robot_obs, scene_obs)
        return self._reset_state(robot_obs, scene_obs)

    def _fingerprint(self) -> dict[str, Any]:
        # harmless for what follows: every reset starts from a cleared simulator (CalvinCore.reset)
        from gevrm_cli.evaluation.sequences import get_sequences

        return render_fingerprint(self.reset_to(get_sequences()[0][0]))


class CalvinSubprocessEnv(_CalvinEvalEnv):
    """EvalEnv speaking the pipe protocol to a server process (``command``)."""

    raw = None  # nothing privileged crosses the process boundary

    def __init__(self, command: list[str]) -> None:
        self.command = command
        try:
            self.proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        except OSError as e:
            raise GevrmError(f"{command[0]}: cannot start the calvin_env server: {e}") from None
        self._call({"cmd": "hello"})
        self.render_fingerprint = self._fingerprint()

    def _call(self, header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None) -> tuple[dict, dict]:
        try:
            send_message(self.proc.stdin, header, arrays)
            reply, out = recv_message(self.proc.stdout)
        except (EOFError, BrokenPipeError, OSError) as e:
            code = self.proc.poll()
            raise GevrmError(
                f"{self.command[0]}: calvin_env server stopped (exit code {code}, {e}); "
                f"its stderr is above. Install hint: {INSTALL_HINT}"
            ) from None
        if not reply.get("ok"):
            if header["cmd"] == "hello":
                raise GevrmError(
                    f"{self.command[0]}: calvin_env server failed to start: {reply.get('error')}"
                )
            raise RuntimeError(f"calvin_env server: {reply.get('error')}")
        return reply, out

    def _reset_state(self, robot_obs: np.ndarray, scene_obs: np.ndarray) -> dict[str, Any]:
        return unflatten_obs(
            self._call({"cmd": "reset"}, {"robot_obs": robot_obs, "scene_obs": scene_obs})[1]
        )

    def step(self, action: np.ndarray) -> dict[str, Any]:
        return unflatten_obs(self._call({"cmd": "step"}, {"action": np.asarray(action, dtype=np.float64)})[1])

    def start_subtask(self) -> None:
        self._call({"cmd": "start_subtask"})

    def solved(self, task: str) -> bool:
        return bool(self._call({"cmd": "solved", "task": task})[0]["solved"])

    def describe(self) -> dict[str, Any]:
        info = self._call({"cmd": "describe"})[0]["describe"]
        return {**info, "mode": "out-of-process", "render_fingerprint": self.render_fingerprint}

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self._call({"cmd": "close"})
            except Exception:
                pass
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


class CalvinInProcessEnv(_CalvinEvalEnv):
    """EvalEnv on calvin_env imported into this process."""

    def __init__(self, root: str | Path, **options: Any) -> None:
        try:
            self.core = CalvinCore(root, **options)
        except Exception as e:
            raise GevrmError(f"{root}: {one_line(e)}") from None
        self.raw = self.core.env
        self.render_fingerprint = self._fingerprint()

    def _reset_state(self, robot_obs: np.ndarray, scene_obs: np.ndarray) -> dict[str, Any]:
        return self.core.reset(robot_obs, scene_obs)

    def step(self, action: np.ndarray) -> dict[str, Any]:
        return self.core.step(action)

    def start_subtask(self) -> None:
        self.core.start_subtask()

    def solved(self, task: str) -> bool:
        return self.core.solved(task)

    def describe(self) -> dict[str, Any]:
        return {**self.core.describe(), "mode": "in-process", "render_fingerprint": self.render_fingerprint}

    def close(self) -> None:
        self.core.close()


def server_command(python: str | Path, root: str | Path, **options: Any) -> list[str]:
    """The server's command line; ``options`` are CalvinCore's keyword arguments (None: its default)."""
    cmd = [str(python), "-u", str(SERVER), "serve", "--root", str(root)]
    for k, v in options.items():
        if v is not None:
            cmd += [f"--{k.replace('_', '-')}", json.dumps(v) if isinstance(v, dict) else str(v)]
    return cmd


def core_options(cfg: Any) -> dict[str, Any]:
    """CalvinCore's keyword arguments from an EvalConfig: every camera/renderer flag is honoured."""
    from gevrm_cli.task_table import TASK_SPECS

    return {
        "renderer": cfg.renderer,
        "static_size": cfg.static_size,
        "gripper_size": cfg.gripper_size,
        "conf_repo": getattr(cfg, "calvin_env_repo", None),
        "tasks": TASK_SPECS,
    }


def check_root(root: str | Path) -> None:
    """Refuse, here and in one line, a ``--calvin-root`` calvin_env could not evaluate on."""
    try:
        kind, path = find_split(Path(root))
    except FileNotFoundError as e:
        raise ConfigError("calvin_root", str(root), str(e).split(": ", 1)[-1]) from None
    info = path / "scene_info.npy"
    if kind == "bare" and info.is_file():
        from gevrm_cli.data.safe_pickle import load_npy

        scenes = load_npy(info)
        if isinstance(scenes, dict) and scenes and EVAL_SCENE not in scenes:
            raise ConfigError(
                "calvin_root", str(path), f"holds {', '.join(map(str, scenes))}; CALVIN evaluates on "
                f"{EVAL_SCENE} (pass the validation split of task_D_D or task_ABC_D)",
            )  # fmt: skip


def make_calvin_env(cfg: Any) -> Any:
    """The EvalEnv for ``--env calvin``: out of process with --calvin-python, else in process."""
    import importlib.util

    if cfg.scene != "D":
        raise ConfigError(
            "scene", cfg.scene, "CALVIN's initial conditions exist for scene D only (mees/calvin#79)"
        )
    if cfg.button_bug is False:
        raise ConfigError(
            "button_bug",
            cfg.button_bug,
            "applies to the builtin env; calvin_env resets its button its own way",
        )
    check_root(cfg.calvin_root)
    if cfg.calvin_python is not None:
        return CalvinSubprocessEnv(server_command(cfg.calvin_python, cfg.calvin_root, **core_options(cfg)))
    if importlib.util.find_spec("calvin_env") is None:
        raise MissingPackageError("calvin_env", INSTALL_HINT)
    return CalvinInProcessEnv(cfg.calvin_root, **core_options(cfg))


def probe(python: str | Path, root: str | Path | None = None, timeout: float = 300) -> dict[str, Any]:
    """Build a calvin_env env in ``python`` (as an evaluation would) and describe it; never raises.

    Importing is not enough: calvin_env fails at construction when, e.g., it is not a git checkout."""
    from gevrm_cli.task_table import TASK_SPECS

    cmd = [str(python), "-u", str(SERVER), "probe", "--tasks", json.dumps(TASK_SPECS)]
    cmd += [] if root is None else ["--root", str(root)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.SubprocessError) as e:
        return {"ok": False, "error": f"{python}: {e}"}
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode == 0 and lines:
        return {"ok": True, "describe": json.loads(lines[-1])}
    err = next((ln for ln in reversed(p.stdout.splitlines()) if ln.startswith("error: ")), None)
    if err is None:
        err = "error: " + ((p.stderr.strip().splitlines() or [f"exit code {p.returncode}"])[-1])
    return {"ok": False, "error": err[len("error: ") :]}
