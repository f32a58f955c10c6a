"""Policies over a websocket with the openpi protocol: the wire format and the evaluator's client.

The protocol is openpi's (``openpi_client.websocket_client_policy`` / ``WebsocketPolicyServer``), so a
JAX or any other policy server can be evaluated on the CALVIN protocol without importing it here:

1. the client connects to ``ws://HOST:PORT``; the server sends one binary message, its metadata (a map);
2. per query the client sends one binary message, the observation map below, and the server answers
   with a binary map holding ``"actions"``; an answer that is a *text* message is an error report
   (openpi's client raises it as ``RuntimeError``) and the connection stays usable.

Messages are msgpack with numpy arrays as ``openpi_client.msgpack_numpy`` encodes them: an array is the
map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": [..]}``, a numpy scalar
``{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}``. Object, void and complex dtypes are
refused both ways (nothing is ever unpickled).

Observation (what ``gevrm eval --policy ws://...`` sends; keys absent when the env has no such camera):

=============================  ===================  ===========================================================
key                            value                meaning
=============================  ===================  ===========================================================
``observation/rgb_static``     uint8 (H, W, 3)      static camera (CALVIN 200 px), perturbed as the arm says
``observation/rgb_gripper``    uint8 (h, w, 3)      gripper camera (CALVIN 84 px)
``observation/robot_obs``      float64 (15,)        CALVIN robot_obs: tcp pos (3), tcp euler (3), gripper width,
                                                    joints (7), gripper action
``observation/scene_obs``      float64 (24,)        CALVIN scene_obs (ground-truth object state; CALVIN hands
                                                    it to policies too, a fair policy ignores it)
``prompt``                     str                  the instruction (CALVIN validation annotation [0])
``reset``                      bool                 true on the first query of every subtask: forget history
``seed``                       int (optional)       on the first query of a chain: the chain's policy seed
=============================  ===================  ===========================================================

Answer: ``{"actions": float (T, 7) or (7,)}``: T >= 1 CALVIN relative actions, each
``[dx, dy, dz, droll, dpitch, dyaw, gripper]`` with the six motion values in [-1, 1] (scaled by the env) and
the gripper's sign read as +1 open / -1 close. The client executes the first ``min(T, action_chunk)``
rows open loop, one env step each, then queries again; other keys of the answer are ignored.

    policy = RemotePolicy("ws://127.0.0.1:8000", action_chunk=4)
    action = policy.step(obs, "open the drawer")
"""

from __future__ import annotations

import collections
import contextlib
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from gevrm_cli.errors import ConfigError, MissingPackageError

PROTOCOL = "openpi-websocket-msgpack-numpy"
ACTION_DIM = 7
ACTION_LAYOUT = (
    "dx dy dz droll dpitch dyaw gripper (CALVIN relative actions; gripper sign: +1 open, -1 close)"
)
OBS_PREFIX = "observation/"
CAMERAS = ("rgb_static", "rgb_gripper")
STATES = ("robot_obs", "scene_obs")
_REFUSED_KINDS = ("V", "O", "c")


class ProtocolError(ValueError):
    """A message that does not follow the protocol (its text is what the server sends back)."""


def _msgpack() -> Any:
    try:
        import msgpack
    except ImportError:
        raise MissingPackageError("msgpack") from None
    return msgpack


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise ProtocolError(f"cannot send numpy dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": arr.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def _dtype(spec: Any) -> np.dtype:
    if isinstance(spec, bytes):
        spec = spec.decode("ascii", "replace")
    try:
        dt = np.dtype(spec)
    except TypeError:
        raise ProtocolError(f"unknown numpy dtype {spec!r}") from None
    if dt.kind in _REFUSED_KINDS:
        raise ProtocolError(f"numpy dtype {dt} is not accepted")
    return dt


def _unpack_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        try:
            dt, shape, data = _dtype(obj[b"dtype"]), tuple(int(s) for s in obj[b"shape"]), obj[b"data"]
        except (KeyError, TypeError, ValueError) as e:
            raise ProtocolError(f"malformed array: {e}") from None
        if any(s < 0 for s in shape) or not isinstance(data, bytes):
            raise ProtocolError(f"malformed array of shape {shape}")
        if len(data) != int(np.prod(shape, dtype=np.int64)) * dt.itemsize:
            raise ProtocolError(f"array data of {len(data)} bytes does not fill shape {shape} of {dt}")
        # a writable copy: np.frombuffer views are read-only and policies may write into observations
        return np.frombuffer(data, dtype=dt).reshape(shape).copy()
    if b"__npgeneric__" in obj:
        try:
            return _dtype(obj[b"dtype"]).type(obj[b"data"])
        except (KeyError, TypeError, ValueError) as e:
            raise ProtocolError(f"malformed numpy scalar: {e}") from None
    return obj


def pack(obj: Any) -> bytes:
    """msgpack bytes of ``obj`` with numpy arrays and scalars in openpi's msgpack_numpy layout."""
    return _msgpack().packb(obj, default=_pack_default, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """The inverse of :func:`pack`; anything that is not such a message raises :class:`ProtocolError`."""
    msgpack = _msgpack()
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"expected a binary message, got {type(data).__name__}")
    try:
        return msgpack.unpackb(bytes(data), object_hook=_unpack_hook, raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises several unrelated types for truncated or foreign bytes
        raise ProtocolError(f"not a msgpack message ({type(e).__name__}: {e})") from None


# ----------------------------------------------------------------------------------------- observations


def observation_message(
    obs: dict[str, Any], instruction: str, reset: bool = False, seed: int | None = None
) -> dict[str, Any]:
    """The wire observation (module table) for an evaluator observation dict."""
    msg: dict[str, Any] = {}
    for cam in CAMERAS:
        img = obs.get("rgb_obs", {}).get(cam)
        if img is not None:
            msg[OBS_PREFIX + cam] = np.ascontiguousarray(img, dtype=np.uint8)
    for key in STATES:
        if obs.get(key) is not None:
            msg[OBS_PREFIX + key] = np.asarray(obs[key], dtype=np.float64)
    msg["prompt"] = str(instruction)
    msg["reset"] = bool(reset)
    if seed is not None:
        msg["seed"] = int(seed)
    return msg


def parse_observation(msg: Any) -> tuple[dict[str, Any], str, bool, int | None]:
    """(evaluator obs dict, instruction, reset, seed) from a wire observation; ProtocolError if malformed."""
    if not isinstance(msg, dict):
        raise ProtocolError(f"expected an observation map, got {type(msg).__name__}")
    prompt = msg.get("prompt")
    if not isinstance(prompt, str):
        raise ProtocolError('observation has no "prompt" string (the instruction)')
    rgb = {}
    for cam in CAMERAS:
        img = msg.get(OBS_PREFIX + cam)
        if img is None:
            continue
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            desc = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise ProtocolError(f"{OBS_PREFIX}{cam} must be a uint8 (H, W, 3) array, got {desc}")
        rgb[cam] = img
    obs: dict[str, Any] = {"rgb_obs": rgb}
    for key in STATES:
        v = msg.get(OBS_PREFIX + key)
        if v is None:
            continue
        if not isinstance(v, np.ndarray) or v.ndim != 1 or v.dtype.kind not in "fiu":
            raise ProtocolError(f"{OBS_PREFIX}{key} must be a 1-D numeric array")
        obs[key] = v.astype(np.float64)
    seed = msg.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
        raise ProtocolError(f'"seed" must be an integer, got {seed!r}')
    return obs, prompt, bool(msg.get("reset", False)), None if seed is None else int(seed)


def parse_actions(answer: Any) -> np.ndarray:
    """The (T, 7) float64 chunk of a server answer; ValueError naming what is wrong otherwise."""
    if not isinstance(answer, dict) or "actions" not in answer:
        keys = sorted(map(str, answer)) if isinstance(answer, dict) else type(answer).__name__
        raise ValueError(f'policy server answered without "actions" (got {keys})')
    a = np.asarray(answer["actions"], dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != ACTION_DIM:
        raise ValueError(
            f"policy server sent actions of shape {np.shape(answer['actions'])}, expected (T, 7)"
        )
    return a


# ----------------------------------------------------------------------------------------- client


def is_remote(spec: str) -> bool:
    return spec.startswith(("ws://", "wss://"))


def check_url(url: str) -> str:
    parts = urlsplit(url)
    if parts.scheme not in ("ws", "wss") or not parts.hostname:
        raise ConfigError("policy", url, "expected a websocket URL like ws://127.0.0.1:8000")
    try:
        parts.port  # noqa: B018 (raises for a non-numeric port)
    except ValueError:
        raise ConfigError("policy", url, "the port must be a number") from None
    return url


class RemotePolicy:
    """The evaluator's policy for ``--policy ws://HOST:PORT``: one websocket connection, openpi protocol.

    ``seed(s)`` and ``reset()`` are forwarded inside the next query (``"seed"``, ``"reset": true``), so a
    stateful server can start a chain and a subtask exactly where an in-process policy would.
    """

    def __init__(self, url: str, action_chunk: int = 1, timeout_s: float = 60.0) -> None:
        if action_chunk < 1:
            raise ConfigError("action_chunk", action_chunk, "must be >= 1")
        self.url, self.action_chunk, self.timeout_s = check_url(url), int(action_chunk), float(timeout_s)
        try:
            from websockets.sync.client import connect
        except ImportError:
            raise MissingPackageError("websockets") from None
        # Entered as a context manager: the one form every websockets >= 13 accepts without a warning.
        self._stack = contextlib.ExitStack()
        try:
            self._ws = self._stack.enter_context(
                connect(url, compression=None, max_size=None, open_timeout=timeout_s, close_timeout=2.0)
            )
        except Exception as e:  # refused, unreachable, timed out, handshake rejected
            raise ConfigError("policy", url, f"cannot connect to the policy server: {e}") from None
        try:
            first = self._ws.recv(timeout=timeout_s)
            self.server_metadata = unpack(first) if not isinstance(first, str) else {"error": first}
        except Exception as e:
            self.close()
            raise ConfigError("policy", url, f"server sent no metadata after connecting: {e}") from None
        if not isinstance(self.server_metadata, dict):
            self.server_metadata = {"metadata": self.server_metadata}
        self._queue: collections.deque[np.ndarray] = collections.deque()
        self._reset_pending = True
        self._seed: int | None = None
        self.n_queries = 0

    def seed(self, seed: int) -> None:
        self._seed = int(seed)

    def reset(self) -> None:
        self._queue.clear()
        self._reset_pending = True

    def infer(self, msg: dict[str, Any]) -> dict[str, Any]:
        """One round trip: send an observation message, return the server's answer map."""
        self._ws.send(pack(msg))
        answer = self._ws.recv(timeout=self.timeout_s)
        if isinstance(answer, str):
            raise RuntimeError(f"policy server error: {answer}")
        self.n_queries += 1
        return unpack(answer)

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        if not self._queue:
            msg = observation_message(obs, instruction, reset=self._reset_pending, seed=self._seed)
            chunk = parse_actions(self.infer(msg))
            self._reset_pending, self._seed = False, None
            self._queue.extend(chunk[i].copy() for i in range(min(len(chunk), self.action_chunk)))
        return self._queue.popleft()

    def fork(self) -> RemotePolicy:
        """A second connection to the same server (its own episode state there)."""
        return RemotePolicy(self.url, self.action_chunk, self.timeout_s)

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.url,
            "class": f"{__name__}.RemotePolicy",
            "protocol": PROTOCOL,
            "action_chunk": self.action_chunk,
            "server": self.server_metadata,
            "privileged": False,
        }

    def close(self) -> None:
        with contextlib.suppress(Exception):  # the peer may be gone already
            self._stack.close()

    def __del__(self) -> None:
        if getattr(self, "_stack", None) is not None:
            self.close()


__all__ = [
    "ACTION_LAYOUT",
    "PROTOCOL",
    "ProtocolError",
    "RemotePolicy",
    "is_remote",
    "observation_message",
    "pack",
    "parse_actions",
    "parse_observation",
    "unpack",
]
