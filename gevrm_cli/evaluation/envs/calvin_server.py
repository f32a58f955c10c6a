"""The calvin_env side of ``--env calvin``: calvin_env and its oracle behind `CalvinCore`, and a server
that speaks the pipe protocol on stdin/stdout.

CALVIN's env needs its own (often numpy-1, hydra-pinned) environment, so this file is also a script,
started under that interpreter (``python calvin_server.py serve --root ROOT``) by `envs.calvin`.
It imports only the standard library, numpy and calvin_env, so gevrm need not be installed there.
Nothing is pickled: each message is a 4-byte big-endian length, a JSON header, then the raw bytes of
the arrays the header lists (name, dtype from a fixed allow-list, shape).

The oracle is calvin_env's own ``Tasks`` configured with gevrm's one task table (`gevrm_cli.task_table`,
docs/calvin.md §2.5), which the gevrm side sends as ``--tasks JSON`` at start-up (gevrm need not be
importable here). Every chain starts from exactly its initial state whatever ran before
(`CalvinCore.reset` clears what calvin_env's own reset keeps), so paired arms and any ``--workers`` see
bit-identical chains. ``describe`` reports what ran, from the process that ran it (calvin_env commit,
that Python's numpy/pybullet).

    python calvin_server.py serve --root ~/calvin/dataset/task_D_D/validation   # what envs.calvin starts
    python calvin_server.py probe                                               # what gevrm doctor runs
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

SPLIT_MARKERS = ("scene_info.npy", "ep_start_end_ids.npy", "lang_annotations")
EVAL_SCENE = "calvin_scene_D"  # CALVIN's initial conditions exist for scene D only (mees/calvin#79)
CAMERAS = ("static", "gripper")  # GR-1's obs_space: only these two render (no tactile, no depth)


def find_split(root: Path) -> tuple[str, Path]:
    """What ``--calvin-root`` names: ``("hydra", split)``, ``("bare", split)`` (a split without
    ``.hydra/merged_config.yaml``) or ``("repo", conf)``. A dataset root (``task_D_D``) resolves to its
    ``validation`` split, like CALVIN's ``evaluate_policy.py --dataset_path``."""
    root = Path(root).expanduser()
    cands = (root, root / "validation", root / "training")
    for cand in cands:
        if (cand / ".hydra" / "merged_config.yaml").is_file():
            return "hydra", cand
    conf = next((c for c in (root / "conf", root / "calvin_env" / "conf") if c.is_dir()), None)
    if conf is not None:
        return "repo", conf
    for cand in cands:
        if any((cand / m).exists() for m in SPLIT_MARKERS) or any(cand.glob("episode_*.npz")):
            return "bare", cand
    raise FileNotFoundError(
        f"{root}: neither a CALVIN split or dataset folder (.hydra/merged_config.yaml, scene_info.npy, "
        "episode_*.npz) nor a calvin_env repo (conf/)"
    )


def _package_conf() -> Path:
    import calvin_env

    return Path(calvin_env.__file__).resolve().parents[1] / "conf"


def one_line(e: BaseException) -> str:
    """The innermost cause of ``e`` as one line (hydra wraps constructor errors in multi-line text)."""
    while e.__cause__ is not None or (e.__context__ is not None and not e.__suppress_context__):
        e = e.__cause__ or e.__context__  # type: ignore[assignment]
    first = (str(e).strip().splitlines() or [""])[0]
    return f"{type(e).__name__}: {first}" if first else type(e).__name__


def _git_state(path: Path) -> dict[str, Any]:
    """The commit of the calvin_env checkout at ``path`` (calvin_env itself reads it at construction)."""
    try:
        out = subprocess.run(
            ["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        )
        dirty = subprocess.run(
            ["git", "-C", str(path), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError) as e:
        return {"commit": None, "error": str(e)}
    if out.returncode != 0:
        return {"commit": None, "error": (out.stderr.strip().splitlines() or ["not a git checkout"])[-1]}
    return {"commit": out.stdout.strip(), "dirty": bool(dirty.stdout.strip())}


class CalvinCore:
    """calvin_env + its Tasks oracle behind a small surface (runs wherever calvin_env imports).

    ``renderer``, ``static_size`` and ``gripper_size`` are applied to calvin_env's own config (``use_egl``
    and the cameras' width/height; a size of 0 drops that camera), so what is recorded is what ran.
    """

    def __init__(
        self,
        root: str | Path,
        renderer: str = "tiny",
        static_size: int = 200,
        gripper_size: int = 84,
        conf_repo: str | Path | None = None,
        tasks: dict[str, list[Any]] | None = None,
    ) -> None:
        if renderer not in ("tiny", "egl"):
            raise ValueError(f"renderer={renderer!r}: expected tiny or egl")
        kind, path = find_split(Path(root))
        cfg, self.source = self._config(kind, path, conf_repo)
        sizes = {"static": int(static_size), "gripper": int(gripper_size)}
        for name in list(cfg.cameras.keys()):
            if name not in CAMERAS or sizes[name] == 0:
                del cfg.cameras[name]
            else:
                cfg.cameras[name].width = cfg.cameras[name].height = sizes[name]
        cfg.env["use_egl"], cfg.env["show_gui"], cfg.env["use_vr"], cfg.env["use_scene_info"] = (
            renderer == "egl", False, False, True,
        )  # fmt: skip
        import hydra

        try:
            self.env = hydra.utils.instantiate(cfg.env)
        except SystemExit:  # calvin_env calls sys.exit() when the EGL plugin does not load
            raise RuntimeError(
                "calvin_env could not load pybullet's EGL renderer plugin; use --renderer tiny"
            ) from None
        except Exception as e:
            msg = one_line(e)
            if "InvalidGitRepositoryError" in msg or "not a repo" in msg:
                raise RuntimeError(
                    f"calvin_env at {_package_conf().parent} is not a git checkout (it reads its own commit "
                    "when it builds an env): install it from `git clone --recurse-submodules "
                    "https://github.com/mees/calvin_env`, not from an archive or a copied folder"
                ) from None
            raise RuntimeError(f"calvin_env could not build its env: {msg}") from None
        self.renderer = "egl" if self.env.use_egl else "tiny"
        from calvin_env.envs.tasks import Tasks

        self.oracle = None if tasks is None else Tasks(tasks)  # None: a probe, which judges nothing
        self.info: dict[str, Any] | None = None
        self.start_info: dict[str, Any] | None = None
        self._closed = False

    @staticmethod
    def _config(kind: str, path: Path, conf_repo: str | Path | None) -> tuple[Any, str]:
        from omegaconf import OmegaConf

        if kind == "hydra":
            return OmegaConf.load(path / ".hydra" / "merged_config.yaml"), str(path)
        conf = path if kind == "repo" else None
        if conf is None:
            conf = Path(conf_repo).expanduser() / "conf" if conf_repo is not None else _package_conf()
            if not conf.is_dir():
                raise FileNotFoundError(
                    f"{path} has no .hydra/merged_config.yaml and {conf} does not exist: "
                    "pass --calvin-env-repo with a calvin_env checkout"
                )
        from hydra import compose, initialize_config_dir

        with initialize_config_dir(config_dir=str(conf.resolve()), version_base=None):
            cfg = compose(
                "config_data_collection", overrides=["cameras=static_and_gripper", f"scene={EVAL_SCENE}"]
            )
        OmegaConf.set_struct(cfg, False)  # compose() returns a read-only structure; cameras are edited
        if kind == "bare":
            note = (
                f"{path} has no .hydra/merged_config.yaml: config composed from {conf} (scene {EVAL_SCENE})"
            )
            print(f"calvin_env: {note}", file=sys.stderr)
            return cfg, note
        return cfg, str(conf)

    def _clear_history(self) -> None:
        """Undo what an earlier chain left in the simulator that calvin_env's reset keeps: body velocities
        (``reset`` only sets poses) and cached contacts, whose impulses warm-start the solver. Moving the
        robot and the blocks out of each other's and the table's reach drops every contact pair."""
        p, cid = self.env.p, self.env.cid
        robot = self.env.robot.robot_uid
        base = p.getBasePositionAndOrientation(robot, physicsClientId=cid)
        movers = [robot, *(obj.uid for obj in self.env.scene.movable_objects)]
        for k, uid in enumerate(movers):
            p.resetBasePositionAndOrientation(
                uid, [10.0 + 5 * k, 10.0, 10.0], [0, 0, 0, 1], physicsClientId=cid
            )
        p.performCollisionDetection(physicsClientId=cid)
        p.resetBasePositionAndOrientation(robot, *base, physicsClientId=cid)
        for b in range(p.getNumBodies(physicsClientId=cid)):
            uid = p.getBodyUniqueId(b, physicsClientId=cid)
            p.resetBaseVelocity(uid, [0, 0, 0], [0, 0, 0], physicsClientId=cid)
            for j in range(p.getNumJoints(uid, physicsClientId=cid)):
                q = p.getJointState(uid, j, physicsClientId=cid)[0]
                p.resetJointState(uid, j, q, 0.0, physicsClientId=cid)

    def reset(self, robot_obs: np.ndarray, scene_obs: np.ndarray) -> dict[str, Any]:
        """Bring the simulator to exactly this start state, whatever ran before (paired arms and any
        ``--workers`` then see bit-identical chains; calvin_env's own reset does not)."""
        self._clear_history()
        # calvin_env keeps the previous chain's gripper command (robot_obs[14]); a fresh env has the robot_obs one
        self.env.robot.gripper_action = 1 if float(robot_obs[14]) > 0 else -1
        obs = self.env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        for button in self.env.scene.buttons:  # the press edge is detected against the previous step
            button.prev_is_pressed = button._is_pressed
        self.info = self.env.get_info()
        return obs

    def step(self, action: np.ndarray) -> dict[str, Any]:
        # a fresh array: the pinned calvin_env scales the caller's action in place (docs/calvin.md §3.9)
        obs, _, _, self.info = self.env.step(np.array(action, dtype=np.float64))
        return obs

    def start_subtask(self) -> None:
        self.start_info = self.info if self.info is not None else self.env.get_info()

    def solved(self, task: str) -> bool:
        if self.oracle is None:
            raise RuntimeError("no task table was given (the gevrm side passes gevrm_cli.task_table)")
        if self.start_info is None or self.info is None:
            return False
        return bool(self.oracle.get_task_info_for_set(self.start_info, self.info, {task}))

    def describe(self) -> dict[str, Any]:
        """What ran, from the process that ran it: calvin_env's commit, this Python's versions, the
        renderer and camera sizes actually configured."""
        import importlib.metadata
        import platform

        import calvin_env
        import pybullet

        pkg = Path(calvin_env.__file__).resolve().parent
        cams = {c.name: [int(c.width), int(c.height)] for c in getattr(self.env, "cameras", [])}
        return {
            "env": "calvin",
            "calvin_env": str(pkg),
            "calvin_env_git": _git_state(pkg),
            "source": self.source,
            "renderer": self.renderer,
            "cameras": cams,
            "button_reset": "calvin_env's own (1431a46: logical state OFF at reset, whatever the LED shows)",
            "server": {
                "python": platform.python_version(),
                "numpy": np.__version__,
                "pybullet": importlib.metadata.version("pybullet"),
                "pybullet_api_version": getattr(pybullet, "getAPIVersion", lambda: None)(),
            },
        }

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        env = self.env
        saved = sys.stdout
        sys.stdout = sys.stderr  # calvin_env prints "disconnecting id N" on stdout
        try:
            env.close()
        finally:
            sys.stdout = saved
        # PlayTableSimEnv.__del__ closes again and pybullet then raises "Not connected to physics server"
        env.close = lambda: None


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
        send_message(out, {"ok": False, "error": one_line(e)})
        return
    serve(core, sys.stdin.buffer, out)


def _main(argv: list[str]) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="gevrm's calvin_env server (speaks the pipe protocol on stdio)")
    ap.add_argument("mode", choices=["serve", "probe"])
    ap.add_argument(
        "--root", help="CALVIN split or dataset folder, or calvin_env repo (probe: default its own)"
    )
    ap.add_argument("--renderer", default="tiny", choices=["tiny", "egl"])
    ap.add_argument("--static-size", type=int, default=200)
    ap.add_argument("--gripper-size", type=int, default=84)
    ap.add_argument("--conf-repo", help="calvin_env checkout whose conf/ is used for a split without .hydra")
    ap.add_argument("--tasks", type=json.loads, help="the oracle's task table as JSON (serve needs it)")
    args = ap.parse_args(argv)
    options = dict(renderer=args.renderer, static_size=args.static_size, gripper_size=args.gripper_size,
                   conf_repo=args.conf_repo, tasks=args.tasks)  # fmt: skip
    if args.mode == "probe":
        out = os.fdopen(os.dup(1), "w")
        os.dup2(2, 1)
        sys.stdout = sys.stderr
        try:
            core = CalvinCore(args.root or _package_conf().parent, **options)
            core.reset(*_probe_state(core))
            desc = core.describe()
            core.close()
        except Exception as e:
            out.write(f"error: {one_line(e)}\n")
            out.flush()
            return 1
        out.write(json.dumps(desc) + "\n")
        out.flush()
        return 0
    if args.root is None or args.tasks is None:
        ap.error("serve needs --root and --tasks")
    serve_stdio(lambda: CalvinCore(args.root, **options))
    return 0


def _probe_state(core: CalvinCore) -> tuple[np.ndarray, np.ndarray]:
    """The env's own current state, to exercise reset without gevrm's initial-state code."""
    st = core.env.get_state_obs()
    return np.asarray(st["robot_obs"]), np.asarray(st["scene_obs"])


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
