"""Sinks (loopback by default), the live RolloutLogger, and `gevrm viz perturb`."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from viz_helpers import rrd_entities

from gevrm_cli.cli.app import run
from gevrm_cli.errors import ConfigError
from gevrm_cli.viz.perturb import perturb_all
from gevrm_cli.viz.rollout import RolloutLogger
from gevrm_cli.viz.sinks import SinkOptions, open_recording, resolve, serve_address, serve_url


def test_serve_address_is_loopback_unless_asked() -> None:
    assert SinkOptions(serve=True).bind == "127.0.0.1"
    assert serve_address(None) == serve_address("") == serve_address("localhost") == "127.0.0.1"
    assert serve_address("0.0.0.0") == "0.0.0.0"
    assert serve_url(SinkOptions(serve=True, port=9000)) == "rerun+http://127.0.0.1:9000/proxy"
    with pytest.raises(ConfigError, match="--bind"):
        serve_address("my-laptop")
    with pytest.raises(ConfigError, match="--connect"):
        SinkOptions(connect="http://x")


def test_default_sink_depends_on_display(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not __import__("sys").platform.startswith("linux"):
        pytest.skip("display detection differs off Linux")
    assert resolve(SinkOptions(), tmp_path / "d.rrd").save == tmp_path / "d.rrd"
    monkeypatch.setenv("DISPLAY", ":0")
    r = resolve(SinkOptions(), tmp_path / "d.rrd")
    assert r.spawn and r.save is None
    assert resolve(SinkOptions(serve=True), tmp_path / "d.rrd").serve  # an explicit choice wins


def _listening(port: int) -> list[str]:
    """Local addresses (hex, /proc/net/tcp) listening on ``port``."""
    rows = Path("/proc/net/tcp").read_text().splitlines()[1:]
    return [
        r.split()[1].split(":")[0]
        for r in rows
        if int(r.split()[1].split(":")[1], 16) == port and r.split()[3] == "0A"
    ]


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp")
def test_serve_binds_loopback_and_stops(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    opts = SinkOptions(serve=True, port=port, save=tmp_path / "s.rrd")
    with open_recording("gevrm-test", opts) as rec:
        rec.log("x", __import__("rerun").Scalars(1.0))
        assert _listening(port) == ["0100007F"]  # 127.0.0.1, not 0.0.0.0
    # the server stops with the recording (its thread shuts down asynchronously: allow a few seconds)
    deadline = time.monotonic() + 10
    while _listening(port) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _listening(port) == []
    assert (tmp_path / "s.rrd").exists()


def test_rollout_logger_streams_chains(tmp_path: Path) -> None:
    rrd = tmp_path / "roll.rrd"
    rng = np.random.default_rng(0)
    with open_recording("gevrm-eval", SinkOptions(save=rrd)) as rec:
        lg = RolloutLogger(rec, every=2)
        for chain in range(2):
            lg.start_chain(chain, ["open_drawer", "turn_on_led"], arm="noise")
            for step in range(6):
                obs = {"rgb_obs": {"rgb_static": rng.integers(0, 255, (20, 20, 3), dtype=np.uint8)}}
                goal = rng.integers(0, 255, (20, 20, 3), dtype=np.uint8) if step < 3 else None
                lg.log_step(step, obs, obs, goal, rng.normal(size=7))
            lg.log_subtask("open_drawer", success=True)
            lg.log_subtask("turn_on_led", success=False)
            lg.end_chain()
    ents = rrd_entities(rrd)
    assert ents["/rollout/obs/perturbed"]["rows"] == 2 * 3  # every 2nd of 6 steps, 2 chains
    assert ents["/rollout/goal"]["rows"] == 2 * 1  # step 2 only (steps counted from 1; goal given for 1..3)
    assert ents["/rollout/action"]["rows"] == 12 and ents["/rollout/action"]["static_rows"] == 1
    assert ents["/rollout/completed"]["rows"] == 2 * 3
    assert {"step", "chain", "chain_step"} <= ents["/rollout/action"]["timelines"]
    assert ents["/rollout/events"]["rows"] == 2 * 4


def test_perturb_all_with_injected_function() -> None:
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    out = perturb_all(frames, seed=0, kinds=["plus"], apply=lambda img, kind, rng: img + 1)
    assert out["plus"].shape == frames.shape and np.all(out["plus"] == 1)


def test_perturb_cli_all_five(calvin_h5: Path, tmp_path: Path) -> None:
    pytest.importorskip("gevrm_cli.perturb")
    from gevrm_cli.perturb import PERTURBATIONS

    rrd = tmp_path / "p.rrd"
    assert (
        run(["viz", "perturb", str(calvin_h5), "--count", "3", "--save", str(rrd), "--png", str(tmp_path)])
        == 0
    )
    ents = rrd_entities(rrd)
    assert ents["/perturb/clean"]["rows"] == 3
    for kind in PERTURBATIONS:
        assert ents[f"/perturb/{kind}"]["rows"] == 3
    img = tmp_path / "frame.png"
    cv2.imwrite(str(img), np.full((32, 32, 3), 128, np.uint8))
    assert run(["viz", "perturb", str(img), "--kind", "noise", "--save", str(rrd)]) == 0
    assert rrd_entities(rrd)["/perturb/noise"]["rows"] == 1
    assert run(["viz", "perturb", str(img), "--kind", "blur", "--save", str(rrd)]) == 2
