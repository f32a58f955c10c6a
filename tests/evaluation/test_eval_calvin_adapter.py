"""The out-of-process calvin_env protocol, against a fake server that speaks it (no calvin_env needed)."""

from __future__ import annotations

import io
import json
import os
import stat
import sys
from pathlib import Path

import numpy as np
import pytest

from gevrm_cli.errors import ConfigError, GevrmError, MissingPackageError
from gevrm_cli.evaluation.envs import calvin as ad
from gevrm_cli.evaluation.envs import calvin_server as server
from gevrm_cli.evaluation.runner import EvalConfig, run_eval
from gevrm_cli.evaluation.sequences import calvin_scene_state, get_sequences

FAKE_SERVER = """
import os, sys
import numpy as np
from gevrm_cli.evaluation.envs.calvin_server import serve_stdio

class FakeCore:
    def __init__(self):
        if os.environ.get("FAKE_FAIL"):
            raise ImportError("No module named 'calvin_env'")
        self.t, self.progress = 0, 0.0
    def _obs(self):
        return {"rgb_obs": {"rgb_static": np.full((8, 8, 3), self.t, np.uint8),
                            "rgb_gripper": np.zeros((4, 4, 3), np.uint8)},
                "depth_obs": {"depth_static": np.zeros((8, 8))},
                "robot_obs": self.robot + self.t, "scene_obs": self.scene}
    def reset(self, robot_obs, scene_obs):
        print("chatter from python")            # must not corrupt the protocol stream
        os.write(1, b"chatter from C\\n")
        self.t, self.robot, self.scene = 0, robot_obs, scene_obs
        return self._obs()
    def step(self, action):
        if action[0] > 5:
            raise ValueError("action out of range")
        self.t += 1
        self.progress += float(action[0])
        return self._obs()
    def start_subtask(self):
        self.progress = 0.0
    def solved(self, task):
        return self.progress >= 1.5
    def describe(self):
        return {"env": "calvin", "renderer": "tiny", "fake": True}
    def close(self):
        pass

serve_stdio(FakeCore)
"""


@pytest.fixture()
def fake_server(tmp_path: Path) -> Path:
    path = tmp_path / "fake_server.py"
    path.write_text(FAKE_SERVER)
    return path


def test_wire_format_roundtrip_without_pickle() -> None:
    buf = io.BytesIO()
    arrays = {
        "img": np.arange(24, dtype=np.uint8).reshape(2, 4, 3),
        "x": np.linspace(0, 1, 5),
        "b": np.array([True]),
    }
    server.send_message(buf, {"cmd": "step", "k": 3}, arrays)
    buf.seek(0)
    header, got = server.recv_message(buf)
    assert header == {"cmd": "step", "k": 3}
    for k, v in arrays.items():
        np.testing.assert_array_equal(got[k], v)
        assert got[k].dtype == v.dtype and got[k].flags.writeable
    with pytest.raises(TypeError, match="dtype"):
        server.send_message(io.BytesIO(), {}, {"o": np.array([object()], dtype=object)})
    evil = io.BytesIO()
    raw = b'{"arrays": [{"name": "o", "dtype": "object", "shape": [1]}]}'
    evil.write(len(raw).to_bytes(4, "big") + raw + b"\0" * 8)
    evil.seek(0)
    with pytest.raises(ValueError, match="not allowed"):
        server.recv_message(evil)
    with pytest.raises(EOFError):
        server.recv_message(io.BytesIO(b"\0\0"))


def test_subprocess_env_speaks_to_a_fake_server(fake_server: Path) -> None:
    env = ad.CalvinSubprocessEnv([sys.executable, str(fake_server)])
    try:
        cond = get_sequences(1000)[0][0]
        obs = env.reset_to(cond)
        robot, scene = calvin_scene_state(cond)
        np.testing.assert_array_equal(obs["robot_obs"], robot)
        np.testing.assert_array_equal(obs["scene_obs"], scene)
        assert obs["rgb_obs"]["rgb_static"].shape == (8, 8, 3) and "depth_obs" not in obs
        env.start_subtask()
        obs = env.step(np.array([1.0, 0, 0, 0, 0, 0, 1]))
        assert obs["rgb_obs"]["rgb_static"][0, 0, 0] == 1 and not env.solved("open_drawer")
        env.step(np.array([1.0, 0, 0, 0, 0, 0, 1]))
        assert env.solved("open_drawer")
        with pytest.raises(RuntimeError, match="action out of range"):
            env.step(np.array([9.0, 0, 0, 0, 0, 0, 1]))
        env.step(np.zeros(7))  # the server survives a failed request
        desc = env.describe()
        assert desc["fake"] and desc["mode"] == "out-of-process"
        assert desc["render_fingerprint"]["frame"] == "chain 0 start, static camera, 8x8"
    finally:
        env.close()
    assert env.proc.returncode == 0


def test_server_start_failure_is_one_clear_error(fake_server: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FAKE_FAIL", "1")
    with pytest.raises(GevrmError, match="failed to start: ImportError"):
        ad.CalvinSubprocessEnv([sys.executable, str(fake_server)])
    with pytest.raises(GevrmError, match="cannot start"):
        ad.CalvinSubprocessEnv([str(fake_server.parent / "no_such_python")])


def test_run_eval_with_env_calvin_out_of_process(fake_server: Path, tmp_path: Path) -> None:
    # A stand-in "calvin python": ignores the adapter's serve arguments and runs the fake server.
    python = tmp_path / "calvin_python"
    python.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{fake_server}"\n')
    python.chmod(python.stat().st_mode | stat.S_IEXEC)
    (tmp_path / "conf").mkdir()  # --calvin-root must look like a calvin_env repo or a split
    cfg = EvalConfig(policy="random", env="calvin", calvin_root=tmp_path, calvin_python=python, chains=3,
                     ep_len=8, out=tmp_path / "eval")  # fmt: skip
    result = run_eval(cfg)
    arm = result.report["arms"]["clean"]
    assert arm["n"] == 3 and arm["errors"] == 0
    assert result.report["meta"]["env"]["mode"] == "out-of-process"
    assert not any("builtin" in r for r in result.report["not_comparable_because"])


def test_make_calvin_env_errors(tmp_path: Path) -> None:
    import importlib.util

    (tmp_path / "conf").mkdir()
    with pytest.raises(ConfigError, match="scene D only"):
        ad.make_calvin_env(EvalConfig(env="calvin", calvin_root=tmp_path, scene="A", out=tmp_path))
    with pytest.raises(ConfigError, match="calvin-root"):
        EvalConfig(env="calvin", out=tmp_path)
    if importlib.util.find_spec("calvin_env") is None:
        with pytest.raises(MissingPackageError, match="calvin-python"):
            ad.make_calvin_env(EvalConfig(env="calvin", calvin_root=tmp_path, out=tmp_path))
    assert ad.server_command("py", tmp_path)[2] == os.path.abspath(server.__file__)


def test_calvin_root_forms_and_scene_check(tmp_path: Path) -> None:
    ds = tmp_path / "task_D_D"
    (ds / "validation" / ".hydra").mkdir(parents=True)
    (ds / "validation" / ".hydra" / "merged_config.yaml").write_text("env: {}\n")
    assert ad.find_split(ds) == ("hydra", ds / "validation")  # dataset root -> its validation split
    bare = tmp_path / "repacked" / "validation"
    bare.mkdir(parents=True)
    np.save(bare / "scene_info.npy", {"calvin_scene_A": [0, 9]}, allow_pickle=True)
    assert ad.find_split(bare.parent) == ("bare", bare)
    with pytest.raises(ConfigError, match="calvin_scene_A; CALVIN evaluates on calvin_scene_D"):
        ad.check_root(bare.parent)
    np.save(bare / "scene_info.npy", {"calvin_scene_D": [0, 9]}, allow_pickle=True)
    ad.check_root(bare)
    with pytest.raises(ConfigError, match="neither a CALVIN split"):
        ad.check_root(tmp_path / "nothing")
    cmd = ad.server_command("py", bare, renderer="egl", static_size=0, gripper_size=84, conf_repo=None)
    assert cmd[-6:] == ["--renderer", "egl", "--static-size", "0", "--gripper-size", "84"]
    cfg = EvalConfig(env="calvin", calvin_root=bare, button_bug=False, out=tmp_path)
    with pytest.raises(ConfigError, match="button_bug"):
        ad.make_calvin_env(cfg)


def test_the_task_table_reaches_the_server_at_start_up(
    fake_server: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The server runs in another Python without gevrm: it gets gevrm's one task table on its command
    line, and its own argument parser hands exactly that table to CalvinCore's oracle."""
    from gevrm_cli.task_table import TASK_SPECS

    argv_file = tmp_path / "argv.json"
    recorder = tmp_path / "recorder.py"
    recorder.write_text(
        "import json, runpy, sys\n"
        f"json.dump(sys.argv[1:], open({str(argv_file)!r}, 'w'))\n"
        f"sys.argv = [{str(fake_server)!r}]\n"
        f"runpy.run_path({str(fake_server)!r}, run_name='__main__')\n"
    )
    python = tmp_path / "calvin_python"
    python.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{recorder}" "$@"\n')
    python.chmod(python.stat().st_mode | stat.S_IEXEC)
    (tmp_path / "conf").mkdir()
    env = ad.make_calvin_env(
        EvalConfig(env="calvin", calvin_root=tmp_path, calvin_python=python, out=tmp_path)
    )
    env.close()
    argv = json.loads(argv_file.read_text())
    assert argv[:3] == ["-u", os.path.abspath(server.__file__), "serve"]

    built: list[dict] = []
    monkeypatch.setattr(server, "serve_stdio", lambda factory: built.append(factory()))
    monkeypatch.setattr(server, "CalvinCore", lambda root, **kw: {"root": root, **kw})
    assert server._main(argv[2:]) == 0
    assert built[0]["tasks"] == TASK_SPECS and list(built[0]["tasks"]) == list(TASK_SPECS)
    assert built[0]["root"] == str(tmp_path) and built[0]["renderer"] == "tiny"
    with pytest.raises(SystemExit):  # a server without a table would judge nothing
        server._main(["serve", "--root", str(tmp_path)])
