"""`gevrm serve`: any gevrm policy behind a websocket with the openpi protocol (see ``evaluation.remote``).

A robot running ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` (or ``gevrm eval --policy
ws://...``) connects, receives the metadata map, and sends observations; every answer is
``{"actions": float64 (1, 7), "server_timing": {"infer_ms": ...}}``: one action per query, because the
served policy keeps its own open-loop chunking (GEVRM's ``action_chunk``) and must see every frame to
plan exactly as it does in process.

Each connection gets its own policy instance (its own history, goals and sampler), built by the
factory when no idle one is left and reused after the connection ends, so concurrent clients (``gevrm
eval --workers 2``) do not mix episodes. A malformed request is answered with a text message (openpi's
client raises it) and the connection keeps serving; a client that disappears ends only its own
connection.

    server = PolicyServer(lambda: load_policy("random"), port=0).start()   # a background thread
    print(server.url); ...; server.shutdown()
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from gevrm_cli.errors import ConfigError, MissingPackageError
from gevrm_cli.evaluation.remote import (
    ACTION_DIM,
    ACTION_LAYOUT,
    CAMERAS,
    OBS_PREFIX,
    PROTOCOL,
    STATES,
    ProtocolError,
    pack,
    parse_observation,
    unpack,
)

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES = 64 * 2**20  # a 200 px frame is 120 kB; this only stops a runaway client


def _seed_policy(policy: Any, seed: int) -> None:
    """What `evaluation.worker.Worker.run` does at a chain start, so served chains match in-process ones."""
    fn = getattr(policy, "seed", None)
    if callable(fn):
        fn(seed)
    if "torch" in sys.modules:  # learned policies that sample with torch's global generator
        sys.modules["torch"].manual_seed(seed)


class PolicyServer:
    """Serves ``make_policy()`` instances over websockets (threads: one per connection)."""

    def __init__(
        self,
        make_policy: Callable[[], Any],
        host: str = "127.0.0.1",
        port: int = 8000,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        self._make = make_policy
        first = make_policy()  # fail before binding when the policy cannot be built
        describe = getattr(first, "describe", None)
        ident = describe() if callable(describe) else {"class": type(first).__qualname__}
        if ident.get("privileged"):
            raise ConfigError(
                "policy",
                ident.get("name", type(first).__name__),
                "reads the simulator (privileged), so it cannot be served; serve a policy that uses pixels",
            )
        self._idle: list[Any] = [first]
        self._lock = threading.Lock()
        self.host, self.requested_port = host, int(port)
        self.metadata = {
            "server": "gevrm",
            "protocol": PROTOCOL,
            "policy": ident,
            "observation_keys": [OBS_PREFIX + k for k in (*CAMERAS, *STATES)] + ["prompt", "reset", "seed"],
            "action_dim": ACTION_DIM,
            "action_horizon": 1,
            "action_layout": ACTION_LAYOUT,
            **(metadata or {}),
        }
        self.connections = 0
        self.requests = 0
        self.errors = 0
        self._server: Any = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle
    def bind(self) -> PolicyServer:
        try:
            from websockets.sync.server import serve
        except ImportError:
            raise MissingPackageError("websockets") from None
        try:
            self._server = serve(
                self._handle,
                self.host,
                self.requested_port,
                compression=None,
                max_size=MAX_MESSAGE_BYTES,
                logger=logging.getLogger(f"{__name__}.websockets"),
            )
        except OSError as e:
            raise ConfigError("--port", self.requested_port, f"cannot listen on {self.host}: {e}") from None
        return self

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError("PolicyServer.port before bind()")
        return int(self._server.socket.getsockname()[1])

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def serve_forever(self) -> None:
        if self._server is None:
            self.bind()
        self._server.serve_forever()

    def start(self) -> PolicyServer:
        """Bind and serve in a daemon thread (tests, benchmarks); :meth:`shutdown` stops it."""
        self.bind()
        self._thread = threading.Thread(target=self._server.serve_forever, name="gevrm-serve", daemon=True)
        self._thread.start()
        return self

    def shutdown(self) -> None:
        if self._server is not None:
            self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.shutdown()

    # ------------------------------------------------------------------ one connection
    def _acquire(self) -> Any:
        with self._lock:
            if self._idle:
                return self._idle.pop()
        return self._make()

    def _release(self, policy: Any) -> None:
        with self._lock:
            self._idle.append(policy)

    def _handle(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        with self._lock:
            self.connections += 1
        peer = getattr(ws, "remote_address", None)
        log.info("connection from %s", peer)
        policy = None
        try:
            policy = self._acquire()
            policy.reset()  # a new connection is a new episode
            ws.send(pack(self.metadata))
            while True:
                data = ws.recv()
                ws.send(self._answer(policy, data))
        except ConnectionClosed:
            log.info("connection from %s closed", peer)
        except Exception as e:  # a broken policy factory or socket: end this connection, keep serving
            log.warning("connection from %s ended: %s: %s", peer, type(e).__name__, e)
        finally:
            if policy is not None:
                self._release(policy)

    def _answer(self, policy: Any, data: Any) -> bytes | str:
        """The reply to one request: packed actions, or a one-line text error (openpi's convention)."""
        with self._lock:
            self.requests += 1
        try:
            if isinstance(data, str):
                raise ProtocolError("expected a binary msgpack message, got text")
            obs, prompt, reset, seed = parse_observation(unpack(data))
        except ProtocolError as e:
            return self._error(f"malformed request: {e}")
        t0 = time.perf_counter()
        try:
            if seed is not None:
                _seed_policy(policy, seed)
            if reset:
                policy.reset()
            action = np.asarray(policy.step(obs, prompt), dtype=np.float64).reshape(-1)
        except Exception as e:
            return self._error(f"policy failed: {type(e).__name__}: {e}")
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            return self._error(f"policy returned {action.tolist()}, expected 7 finite values")
        infer_ms = (time.perf_counter() - t0) * 1e3
        return pack({"actions": action[None], "server_timing": {"infer_ms": infer_ms}})

    def _error(self, message: str) -> str:
        with self._lock:
            self.errors += 1
        log.warning("%s", message)
        return f"error: {message}"


__all__ = ["MAX_MESSAGE_BYTES", "PolicyServer"]
