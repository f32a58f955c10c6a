"""``--env calvin``: drive the real ``calvin_env`` in process, or out of process in its own Python.

CALVIN's env needs its own (often numpy-1, hydra-pinned) environment. When ``calvin_env`` imports here it
runs in process; with ``--calvin-python PATH`` this file is started under that interpreter as a server
(``python calvin_env_adapter.py serve --root ROOT``) and spoken to over stdin/stdout pipes. Nothing is
pickled: each message is a 4-byte big-endian length, a JSON header, then the raw bytes of the arrays the
header lists (name, dtype from a fixed allow-list, shape). The server half imports only the standard
library, numpy and calvin_env, so gevrm need not be installed there.

The oracle is calvin_env's own ``Tasks`` configured with ``CALVIN_TASKS`` (calvin.md §2.5, the table of
``new_playtable_tasks.yaml``), and initial states come from `sequences.calvin_scene_state` (CALVIN's
``get_env_state_for_initial_condition``, scene D), so the chain protocol is CALVIN's exactly.

    gevrm eval --env calvin --calvin-root ~/calvin/dataset/task_ABC_D/validation --policy mypkg:Policy
    gevrm eval --env calvin --calvin-root ~/calvin/dataset/task_ABC_D/validation \\
        --calvin-python ~/calvin/.venv/bin/python --policy mypkg:Policy
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path
from typing import IO, Any

import numpy as np

PROTOCOL_VERSION = 1
ALLOWED_DTYPES = {"uint8", "int32", "int64", "float32", "float64", "bool"}
MAX_HEADER = 1 << 20
INSTALL_HINT = (
    "git clone --recurse-submodules https://github.com/mees/calvin_env && pip install -e calvin_env "
    "(into this Python), or point --calvin-python at a Python where `import calvin_env` works"
)

# calvin_env Tasks config (new_playtable_tasks.yaml, calvin.md §2.5): task -> [method, *args], in id order.
_C = ("red", "blue", "pink")
CALVIN_TASKS: dict[str, list[Any]] = {
    **{f"rotate_{c}_block_{d}": ["rotate_object", f"block_{c}", a] for c in _C for d, a in (("right", -60), ("left", 60))},
    **{f"push_{c}_block_{d}": ["push_object", f"block_{c}", x, 0] for c in _C for d, x in (("right", 0.1), ("left", -0.1))},
    "move_slider_left": ["move_door_rel", "base__slide", 0.15],
    "move_slider_right": ["move_door_rel", "base__slide", -0.15],
    "open_drawer": ["move_door_rel", "base__drawer", 0.12],
    "close_drawer": ["move_door_rel", "base__drawer", -0.12],
    **{
        f"lift_{c}_block_{where}": ["lift_object", f"block_{c}", dz, "table", link]
        for c in _C
        for where, dz, link in (("table", 0.05, "base_link"), ("slider", 0.03, "plank_link"), ("drawer", 0.05, "drawer_link"))
    },
    "place_in_slider": ["place_object", "table", "plank_link"],
    "place_in_drawer": ["place_object", "table", "drawer_link"],
    "stack_block": ["stack_objects"],
    "unstack_block": ["unstack_objects"],
    "turn_on_lightbulb": ["toggle_light", "lightbulb", 0, 1],
    "turn_off_lightbulb": ["toggle_light", "lightbulb", 1, 0],
    "turn_on_led": ["toggle_light", "led", 0, 1],
    "turn_off_led": ["toggle_light", "led", 1, 0],
    "push_into_drawer": ["push_object_into", ["block_red", "block_blue", "block_pink"], "table", "base_link", "table", "drawer_link"],
}  # fmt: skip

# ----------------------------------------------------------------------------------------- wire format


def _read_exact(stream: IO[bytes], n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = stream.read(n - len(buf))
        if not chunk:
            raise EOFError(f"pipe closed after {len(buf)} of {n} bytes")
        buf += chunk
    return bytes(buf)


def send_message(
    stream: IO[bytes], header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None
) -> None:
    """Write one message: length, JSON header (with the array table), raw array bytes."""
    arrays = {k: np.ascontiguousarray(v) for k, v in (arrays or {}).items()}
    table = []
    for name, a in arrays.items():
        if a.dtype.name not in ALLOWED_DTYPES:
            raise TypeError(f"array {name!r} has dtype {a.dtype}, not in {sorted(ALLOWED_DTYPES)}")
        table.append({"name": name, "dtype": a.dtype.name, "shape": list(a.shape)})
    raw = json.dumps({**header, "arrays": table}).encode()
    stream.write(struct.pack(">I", len(raw)) + raw)
    for a in arrays.values():
        stream.write(a.tobytes())
    stream.flush()


def recv_message(stream: IO[bytes]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read one message; arrays come back as writable numpy arrays (never unpickled)."""
    (n,) = struct.unpack(">I", _read_exact(stream, 4))
    if n > MAX_HEADER:
        raise ValueError(f"message header of {n} bytes is larger than {MAX_HEADER}: not a gevrm-calvin peer")
    header = json.loads(_read_exact(stream, n))
    arrays = {}
    for spec in header.pop("arrays", []):
        if spec["dtype"] not in ALLOWED_DTYPES:
            raise ValueError(f"array {spec['name']!r}: dtype {spec['dtype']!r} not allowed")
        dtype, shape = np.dtype(spec["dtype"]), tuple(int(s) for s in spec["shape"])
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        arrays[spec["name"]] = np.frombuffer(_read_exact(stream, nbytes), dtype=dtype).reshape(shape).copy()
    return header, arrays


def flatten_obs(obs: dict[str, Any]) -> dict[str, np.ndarray]:
    """CALVIN obs -> flat arrays: ``rgb_obs/rgb_static``, ``robot_obs``, ``scene_obs`` (depth is dropped)."""
    flat = {f"rgb_obs/{k}": np.asarray(v) for k, v in obs.get("rgb_obs", {}).items()}
    for k in ("robot_obs", "scene_obs"):
        if k in obs:
            flat[k] = np.asarray(obs[k], dtype=np.float64)
    return flat


def unflatten_obs(flat: dict[str, np.ndarray]) -> dict[str, Any]:
    obs: dict[str, Any] = {"rgb_obs": {}}
    for k, v in flat.items():
        if k.startswith("rgb_obs/"):
            obs["rgb_obs"][k.split("/", 1)[1]] = v
        else:
            obs[k] = v
    return obs


# ----------------------------------------------------------------------------------------- calvin side


def _find_split(root: Path) -> Path | None:
    for cand in (root, root / "validation", root / "training"):
        if (cand / ".hydra" / "merged_config.yaml").is_file():
            return cand
    return None


class CalvinCore:
    """calvin_env + its Tasks oracle behind a small surface (runs wherever calvin_env imports)."""

    def __init__(self, root: str | Path) -> None:
        root = Path(root).expanduser()
        split = _find_split(root)
        if split is not None:
            from calvin_env.envs.play_table_env import get_env

            # GR-1's obs_space: only the static and gripper cameras render (no tactile, no depth).
            obs_space = {"rgb_obs": ["rgb_static", "rgb_gripper"], "depth_obs": [], "state_obs": ["robot_obs"],
                         "actions": ["rel_actions"], "language": ["language"]}  # fmt: skip
            self.env = get_env(split, obs_space=obs_space, show_gui=False)
            self.source = str(split)
        else:
            conf = next((c for c in (root / "conf", root / "calvin_env" / "conf") if c.is_dir()), None)
            if conf is None:
                raise FileNotFoundError(
                    f"{root}: neither a CALVIN split folder (.hydra/merged_config.yaml) nor a calvin_env repo (conf/)"
                )
            import hydra
            from hydra import compose, initialize_config_dir

            with initialize_config_dir(config_dir=str(conf.resolve()), version_base=None):
                cfg = compose("config_data_collection", overrides=["cameras=static_and_gripper"])
            cfg.env["use_egl"], cfg.env["show_gui"], cfg.env["use_vr"], cfg.env["use_scene_info"] = (
                False,
                False,
                False,
                True,
            )
            self.env = hydra.utils.instantiate(cfg.env)
            self.source = str(conf)
        from calvin_env.envs.tasks import Tasks

        self.oracle = Tasks(CALVIN_TASKS)
        self.info: dict[str, Any] | None = None
        self.start_info: dict[str, Any] | None = None

    def reset(self, robot_obs: np.ndarray, scene_obs: np.ndarray) -> dict[str, Any]:
        obs = self.env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        self.info = self.env.get_info()
        return obs

    def step(self, action: np.ndarray) -> dict[str, Any]:
        # a fresh array: the pinned calvin_env scales the caller's action in place (calvin.md §3.9)
        obs, _, _, self.info = self.env.step(np.array(action, dtype=np.float64))
        return obs

    def start_subtask(self) -> None:
        self.start_info = self.info if self.info is not None else self.env.get_info()

    def solved(self, task: str) -> bool:
        if self.start_info is None or self.info is None:
            return False
        return bool(self.oracle.get_task_info_for_set(self.start_info, self.info, {task}))

    def describe(self) -> dict[str, Any]:
        import calvin_env

        try:
            import pybullet

            pb_api = pybullet.getAPIVersion()
        except Exception:
            pb_api = None
        cams = {
            c.name: [getattr(c, "width", None), getattr(c, "height", None)]
            for c in getattr(self.env, "cameras", [])
        }
        return {
            "env": "calvin",
            "calvin_env": os.path.dirname(calvin_env.__file__),
            "source": self.source,
            "renderer": "egl" if getattr(self.env, "use_egl", False) else "tiny",
            "cameras": cams,
            "pybullet_api_version": pb_api,
            "numpy": np.__version__,
        }

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if callable(close):
            close()


def serve(core: Any, inp: IO[bytes], out: IO[bytes]) -> None:
    """Answer requests until ``close`` or EOF; an exception becomes an ``ok: false`` reply."""
    while True:
        try:
            header, arrays = recv_message(inp)
        except EOFError:
            return
        cmd = header.get("cmd")
        try:
            if cmd == "hello":
                send_message(out, {"ok": True, "protocol": PROTOCOL_VERSION})
            elif cmd == "reset":
                send_message(
                    out, {"ok": True}, flatten_obs(core.reset(arrays["robot_obs"], arrays["scene_obs"]))
                )
            elif cmd == "step":
                send_message(out, {"ok": True}, flatten_obs(core.step(arrays["action"])))
            elif cmd == "start_subtask":
                core.start_subtask()
                send_message(out, {"ok": True})
            elif cmd == "solved":
                send_message(out, {"ok": True, "solved": bool(core.solved(header["task"]))})
            elif cmd == "describe":
                send_message(out, {"ok": True, "describe": core.describe()})
            elif cmd == "close":
                core.close()
                send_message(out, {"ok": True})
                return
            else:
                send_message(out, {"ok": False, "error": f"unknown command {cmd!r}"})
        except Exception as e:
            send_message(out, {"ok": False, "error": f"{type(e).__name__}: {e}"})


def serve_stdio(core_factory: Any) -> None:
    """Run a server on this process's stdin/stdout; C-level prints (pybullet) are moved to stderr."""
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    try:
        core = core_factory()
    except Exception as e:
        send_message(out, {"ok": False, "error": f"{type(e).__name__}: {e}"})
        return
    serve(core, sys.stdin.buffer, out)


# ----------------------------------------------------------------------------------------- gevrm side


class CalvinSubprocessEnv:
    """EvalEnv speaking the pipe protocol to a server process (``command``)."""

    raw = None  # nothing privileged crosses the process boundary

    def __init__(self, command: list[str]) -> None:
        from gevrm_cli.errors import GevrmError

        self.command = command
        try:
            self.proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        except OSError as e:
            raise GevrmError(f"{command[0]}: cannot start the calvin_env server: {e}") from None
        self._call({"cmd": "hello"})

    def _call(self, header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None) -> tuple[dict, dict]:
        from gevrm_cli.errors import GevrmError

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

    def reset_to(self, condition: dict[str, Any]) -> dict[str, Any]:
        from gevrm_cli.evaluation.sequences import calvin_scene_state

        robot_obs, scene_obs = calvin_scene_state(condition)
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
        return {**self._call({"cmd": "describe"})[0]["describe"], "mode": "out-of-process"}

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


class CalvinInProcessEnv:
    """EvalEnv on calvin_env imported into this process."""

    def __init__(self, root: str | Path) -> None:
        self.core = CalvinCore(root)
        self.raw = self.core.env

    def reset_to(self, condition: dict[str, Any]) -> dict[str, Any]:
        from gevrm_cli.evaluation.sequences import calvin_scene_state

        return self.core.reset(*calvin_scene_state(condition))

    def step(self, action: np.ndarray) -> dict[str, Any]:
        return self.core.step(action)

    def start_subtask(self) -> None:
        self.core.start_subtask()

    def solved(self, task: str) -> bool:
        return self.core.solved(task)

    def describe(self) -> dict[str, Any]:
        return {**self.core.describe(), "mode": "in-process"}

    def close(self) -> None:
        self.core.close()


def server_command(python: str | Path, root: str | Path) -> list[str]:
    return [str(python), "-u", str(Path(__file__).resolve()), "serve", "--root", str(root)]


def make_calvin_env(cfg: Any) -> Any:
    """The EvalEnv for ``--env calvin``: out of process with --calvin-python, else in process."""
    import importlib.util

    from gevrm_cli.errors import ConfigError, MissingPackageError

    if cfg.scene != "D":
        raise ConfigError(
            "scene", cfg.scene, "CALVIN's initial conditions exist for scene D only (mees/calvin#79)"
        )
    if cfg.calvin_python is not None:
        return CalvinSubprocessEnv(server_command(cfg.calvin_python, cfg.calvin_root))
    if importlib.util.find_spec("calvin_env") is None:
        raise MissingPackageError("calvin_env", INSTALL_HINT)
    return CalvinInProcessEnv(cfg.calvin_root)


def _main(argv: list[str]) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="gevrm's calvin_env server (speaks the pipe protocol on stdio)")
    ap.add_argument("mode", choices=["serve"])
    ap.add_argument("--root", required=True, help="CALVIN split folder or calvin_env repo")
    args = ap.parse_args(argv)
    serve_stdio(lambda: CalvinCore(args.root))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
