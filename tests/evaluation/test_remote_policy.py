"""Remote policies over openpi's websocket protocol: `gevrm serve` with the real openpi client, and
`gevrm eval --policy ws://...` against a server written with openpi_client's own msgpack_numpy."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from evaluation.evalfakes import FakeEnv
from evaluation.tinygevrm import make as TinyGevrm
from gevrm_cli.cli.app import run
from gevrm_cli.evaluation import remote
from gevrm_cli.evaluation.policy_loader import RandomPolicy, load_policy
from gevrm_cli.evaluation.runner import EvalConfig, run_eval
from gevrm_cli.evaluation.server import PolicyServer

msgpack_numpy = pytest.importorskip("openpi_client.msgpack_numpy")
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402
from websockets.sync.server import serve as ws_serve  # noqa: E402

FAKE_ENV = "evaluation.evalfakes:make_env"
ROOT = Path(__file__).resolve().parents[2]


def _obs(t: int, size: int = 16) -> dict:
    env = FakeEnv()
    env.size, env.t, env.led, env.last = size, t, 0, np.zeros(7)
    return env._obs()


# ----------------------------------------------------------------------------------------- wire format


def test_wire_format_is_openpi_msgpack_numpy_both_ways() -> None:
    msg = remote.observation_message(_obs(3), "open the drawer", reset=True, seed=11)
    # ours -> openpi's decoder, and openpi's encoder -> ours: the same arrays, dtypes and shapes
    theirs = msgpack_numpy.unpackb(remote.pack(msg))
    back = remote.unpack(msgpack_numpy.packb(msg))
    for decoded in (theirs, back):
        assert decoded["prompt"] == "open the drawer" and decoded["reset"] is True and decoded["seed"] == 11
        img = decoded["observation/rgb_static"]
        assert img.dtype == np.uint8 and img.shape == (16, 16, 3)
        np.testing.assert_array_equal(img, msg["observation/rgb_static"])
        np.testing.assert_array_equal(decoded["observation/robot_obs"], np.arange(15) + 3.0)
    obs, prompt, reset, seed = remote.parse_observation(back)
    assert (prompt, reset, seed) == ("open the drawer", True, 11)
    assert obs["scene_obs"].shape == (24,) and set(obs["rgb_obs"]) == {"rgb_static"}
    assert remote.unpack(remote.pack(np.float32(2.5))) == np.float32(2.5)


@pytest.mark.parametrize(
    ("payload", "problem"),
    [
        (b"\xc1\xc1garbage", "not a msgpack message"),
        ({"prompt": 3}, 'no "prompt"'),
        ({"prompt": "x", "observation/rgb_static": np.zeros((4, 4), np.uint8)}, "uint8 (H, W, 3)"),
        ({"prompt": "x", "observation/rgb_static": np.zeros((4, 4, 3), np.float32)}, "uint8 (H, W, 3)"),
        ({"prompt": "x", "seed": "seven"}, '"seed" must be an integer'),
        (
            {"prompt": "x", "a": {b"__ndarray__": True, b"data": b"12", b"dtype": "<f8", b"shape": [3]}},
            "does not fill shape",
        ),
        (
            {"prompt": "x", "a": {b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}},
            "not accepted",
        ),
    ],
)
def test_malformed_observations_name_the_problem(payload, problem: str) -> None:
    data = payload if isinstance(payload, bytes) else msgpack_numpy.packb(payload)
    with pytest.raises(remote.ProtocolError, match=re.escape(problem)):
        remote.parse_observation(remote.unpack(data))


def test_actions_are_checked_for_layout() -> None:
    assert remote.parse_actions({"actions": np.ones(7)}).shape == (1, 7)
    assert remote.parse_actions({"actions": np.ones((4, 7), np.float32)}).dtype == np.float64
    with pytest.raises(ValueError, match="expected \\(T, 7\\)"):
        remote.parse_actions({"actions": np.ones((2, 6))})
    with pytest.raises(ValueError, match='without "actions"'):
        remote.parse_actions({"action": np.ones(7)})


# ----------------------------------------------------------------------------------------- gevrm serve


def test_openpi_client_gets_the_in_process_actions_of_a_learned_policy() -> None:
    local = TinyGevrm()
    with PolicyServer(TinyGevrm, port=0) as server:
        client = WebsocketClientPolicy(server.url)
        meta = client.get_server_metadata()
        assert meta["protocol"] == remote.PROTOCOL and meta["policy"]["name"] == "gevrm"
        assert meta["action_dim"] == 7 and "observation/rgb_static" in meta["observation_keys"]
        for chain_seed in (5, 6):  # a chain: seed + reset, then a second subtask: reset only
            local.seed(chain_seed)
            for sub in range(2):
                local.reset()
                for t in range(5):
                    obs = _obs(10 * sub + t)
                    want = local.step(obs, "open the drawer")
                    msg = remote.observation_message(obs, "open the drawer", reset=t == 0)
                    if t == 0 and sub == 0:
                        msg["seed"] = chain_seed
                    got = client.infer(msg)["actions"]
                    assert got.shape == (1, 7)
                    np.testing.assert_array_equal(got[0], want)  # bit-identical, stochastic sampler included
        assert server.errors == 0


def test_server_answers_bad_requests_and_survives_dead_clients() -> None:
    with PolicyServer(lambda: load_policy("random"), port=0) as server:
        client = WebsocketClientPolicy(server.url)
        with pytest.raises(RuntimeError, match="malformed request"):
            client.infer({"observation/rgb_static": np.zeros((4, 4), np.uint8), "prompt": "x"})
        client._ws.send("not msgpack")  # text frame
        assert "expected a binary msgpack message" in client._ws.recv()
        # the same connection still serves
        assert client.infer({"prompt": "x", "seed": 3})["actions"].shape == (1, 7)
        # a client that vanishes mid-request (no close frame) ends only its own connection
        sock = socket.create_connection(("127.0.0.1", server.port))
        sock.sendall(
            b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        sock.recv(4096)
        sock.sendall(b"\x82\xfe\x10\x00\x00\x00\x00\x00partial")  # a 4 kB frame header, then silence
        sock.close()
        time.sleep(0.2)
        again = WebsocketClientPolicy(server.url)
        a = again.infer({"prompt": "x", "seed": 3, "reset": True})["actions"][0]
        want = RandomPolicy()
        want.seed(3)
        np.testing.assert_array_equal(a, want.step({}, "x"))
        assert server.errors == 2 and server.connections == 3


def test_privileged_policies_are_not_served() -> None:
    from gevrm_cli.errors import ConfigError

    with pytest.raises(ConfigError, match="privileged"):
        PolicyServer(lambda: load_policy("expert"), port=0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _default_sigint() -> None:
    """In the child: Ctrl-C as a terminal delivers it. A background job's shell ignores SIGINT, and an
    ignored signal is inherited across exec, so the server would never see the test's Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_gevrm_serve_cli_binds_loopback_and_serves_the_openpi_client(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "gevrm_cli", "serve", "--policy", "random", "--port", str(port)],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=_default_sigint,
    )
    try:
        line = proc.stderr.readline()
        assert f"on ws://127.0.0.1:{port}" in line, line
        client = WebsocketClientPolicy(f"ws://127.0.0.1:{port}")
        assert client.get_server_metadata()["policy"]["name"] == "random"
        got = client.infer({"prompt": "open the drawer", "seed": 9, "reset": True})["actions"][0]
        want = RandomPolicy()
        want.seed(9)
        np.testing.assert_array_equal(got, want.step({}, "open the drawer"))
    finally:
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=30)[1]
    assert proc.returncode == 0, rest
    assert "served 1 requests on 1 connections (0 errors)" in rest


def test_serve_cli_refuses_bad_bind_and_the_expert(capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["serve", "--policy", "random", "--bind", "my-laptop"]) == 2
    assert "--bind='my-laptop'" in capsys.readouterr().err
    assert run(["serve", "--policy", "expert", "--port", "0"]) == 2
    assert "privileged" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------- gevrm eval ws://


class ChunkServer:
    """A policy server in openpi's style (websockets + openpi_client.msgpack_numpy, metadata on connect,
    errors as text): answers 4-action chunks of x = 0.25 and records (t, reset, seed) of every query."""

    def __init__(self, actions: np.ndarray | None = None) -> None:
        self.actions = np.tile([0.25, 0, 0, 0, 0, 0, 1.0], (4, 1)) if actions is None else actions
        self.queries: list[tuple[int, bool, object]] = []
        self.server = ws_serve(self._handler, "127.0.0.1", 0, compression=None, max_size=None)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.url = f"ws://127.0.0.1:{self.server.socket.getsockname()[1]}"

    def _handler(self, ws) -> None:
        packer = msgpack_numpy.Packer()
        ws.send(packer.pack({"name": "chunky"}))
        while True:
            try:
                obs = msgpack_numpy.unpackb(ws.recv())
            except Exception:
                return
            t = int(obs["observation/robot_obs"][0])  # FakeEnv: robot_obs = arange(15) + t
            self.queries.append((t, bool(obs["reset"]), obs.get("seed")))
            ws.send(packer.pack({"actions": self.actions}))

    def __enter__(self) -> ChunkServer:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()


def test_eval_executes_server_chunks_open_loop(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with ChunkServer() as srv:
        argv = ["eval", "--policy", srv.url, "--action-chunk", "4", "--env", FAKE_ENV, "--chains", "1"]
        assert run([*argv, "--out", str(tmp_path / "e"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["arms"]["clean"]["avg_len"] == 5.0
    rec = json.loads((tmp_path / "e" / "chains.jsonl").read_text())
    assert rec["steps"] == [6] * 5  # 0.25 per step: solved at step 6 of each subtask
    # 4 actions open loop (t = 0..3), a query at t = 4; a new subtask (reset) drops the rest of the chunk
    times = [q[0] for q in srv.queries]
    assert times == [0, 4, 6, 10, 12, 16, 18, 22, 24, 28]
    assert [q[1] for q in srv.queries] == [True, False] * 5
    assert srv.queries[0][2] is not None and all(q[2] is None for q in srv.queries[1:])
    assert rec["policy"]["server"] == {"name": "chunky"} and rec["policy"]["action_chunk"] == 4


def test_eval_of_a_served_policy_equals_the_in_process_eval(tmp_path: Path) -> None:
    cfg = dict(chains=4, env=FAKE_ENV, ep_len=12, perturb="rotation", paired=True, static_size=16)
    with PolicyServer(lambda: load_policy("random"), port=0) as server:
        served = run_eval(EvalConfig(policy=server.url, out=tmp_path / "ws", workers=0, **cfg))
    local = run_eval(EvalConfig(policy="random", out=tmp_path / "local", **cfg))
    assert served.report["arms"] == local.report["arms"]
    assert 0 < local.report["arms"]["clean"]["avg_len"] < 5  # some subtasks solved, some not

    def chains(p: Path) -> list:
        recs = [json.loads(x) for x in (p / "chains.jsonl").read_text().splitlines()]
        return sorted((r["arm"], r["chain"], r["steps"], r["completed"], r["perturb_params"]) for r in recs)

    assert chains(tmp_path / "ws") == chains(tmp_path / "local")


def test_bad_server_answers_are_failed_chains_and_no_server_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with ChunkServer(actions=np.zeros((2, 5))) as srv:
        r = run_eval(EvalConfig(policy=srv.url, env=FAKE_ENV, chains=2, out=tmp_path / "bad"))
    assert r.errors and "expected (T, 7)" in r.errors[0]
    assert r.report["arms"]["clean"]["avg_len"] == 0
    dead = f"ws://127.0.0.1:{_free_port()}"
    assert (
        run(["eval", "--policy", dead, "--env", FAKE_ENV, "--chains", "1", "--out", str(tmp_path / "d")]) == 2
    )
    assert "cannot connect to the policy server" in capsys.readouterr().err
    assert run(["eval", "--policy", "random", "--action-chunk", "2", "--out", str(tmp_path / "c")]) == 2
    assert "applies to ws:// and gevrm policies" in capsys.readouterr().err
