"""Where a `gevrm viz` recording goes: an .rrd file, a loopback gRPC server, a running viewer, or a spawned one.

    opts = SinkOptions(save=Path("runs/viz/dataset.rrd"))
    with open_recording("gevrm-viz-dataset", opts, blueprint=bp) as rec:
        rec.log("x", rr.Scalars(1.0))

Several sinks combine (``--save f.rrd --serve`` writes the file and serves live). With no sink flag,
a machine with a display spawns the viewer and a headless one saves to the default path (LeRobot
#342: spawning without a display crashes). ``--serve`` binds 127.0.0.1 unless ``--bind`` says
otherwise, because rerun's own default is 0.0.0.0 (docs/ecosystem.md §2.2).
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gevrm_cli.errors import ConfigError, GevrmError

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
DEFAULT_GRPC_PORT = 9876


@dataclass
class SinkOptions:
    """The sink flags shared by every `gevrm viz` command."""

    save: Path | None = None
    """Write the recording to this .rrd file."""
    serve: bool = False
    """Serve the recording over gRPC (connect with `rerun rerun+http://HOST:PORT/proxy`)."""
    bind: str = LOOPBACK
    """Address the gRPC server binds (loopback unless set; 0.0.0.0 exposes it to the network)."""
    port: int = DEFAULT_GRPC_PORT
    """gRPC server port."""
    connect: str | None = None
    """Stream to a running viewer at this URL (rerun+http://HOST:PORT/proxy)."""
    spawn: bool = False
    """Start a native viewer and stream to it."""

    def __post_init__(self) -> None:
        if not 0 <= int(self.port) <= 65535:
            raise ConfigError("--port", self.port, "must be in 0..65535")
        self.bind = serve_address(self.bind)
        if self.connect is not None and not self.connect.startswith(
            ("rerun://", "rerun+http://", "rerun+https://")
        ):
            raise ConfigError(
                "--connect", self.connect, "expected a URL like rerun+http://127.0.0.1:9876/proxy"
            )
        if self.save is not None and Path(self.save).suffix != ".rrd":
            raise ConfigError("--save", self.save, "must end in .rrd")

    @property
    def any_chosen(self) -> bool:
        return self.save is not None or self.serve or self.connect is not None or self.spawn


def serve_address(bind: str | None) -> str:
    """The IP the gRPC server binds: loopback by default; any other address only when asked for."""
    if bind is None or bind == "" or bind == "localhost":
        return LOOPBACK
    try:
        return str(ipaddress.ip_address(bind))
    except ValueError:
        raise ConfigError("--bind", bind, "must be an IP address such as 127.0.0.1 or 0.0.0.0") from None


def has_display() -> bool:
    """Whether a native viewer could open a window here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def resolve(opts: SinkOptions, default_save: Path) -> SinkOptions:
    """Fill in the default sink: spawn with a display, else save to ``default_save``."""
    if opts.any_chosen:
        return opts
    if has_display():
        return SinkOptions(spawn=True, bind=opts.bind, port=opts.port)
    return SinkOptions(save=Path(default_save), bind=opts.bind, port=opts.port)


def serve_url(opts: SinkOptions) -> str:
    """The URL a viewer connects to for a served recording."""
    host = LOOPBACK if opts.bind in ("0.0.0.0", "::") else opts.bind
    host = f"[{host}]" if ":" in host else host
    return f"rerun+http://{host}:{opts.port}/proxy"


def partial_path(final: Path) -> Path:
    """Where an .rrd is written until the recording finishes (renamed over ``final`` on success)."""
    return final.with_name(f".{final.stem}.partial.rrd")


def _sinks(rr: Any, opts: SinkOptions) -> list[Any]:
    sinks: list[Any] = []
    if opts.save is not None:
        Path(opts.save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(partial_path(Path(opts.save)))))
    if opts.serve:
        if not hasattr(rr, "GrpcServerSink"):
            raise GevrmError(
                "--serve needs rerun-sdk >= 0.36 (GrpcServerSink, to bind loopback only); "
                "upgrade with `pip install -U rerun-sdk` or use --save"
            )
        sinks.append(rr.GrpcServerSink(bind_ip=opts.bind, port=int(opts.port)))
    if opts.spawn:
        # The viewer listens on its own port; stream to it like --connect.
        rr.spawn(port=int(opts.port), connect=False)
        sinks.append(rr.GrpcSink(f"rerun+http://{LOOPBACK}:{opts.port}/proxy"))
    if opts.connect is not None:
        sinks.append(rr.GrpcSink(opts.connect))
    return sinks


@contextlib.contextmanager
def open_recording(
    application_id: str,
    opts: SinkOptions,
    *,
    recording_name: str | None = None,
    blueprint: Any = None,
) -> Iterator[Any]:
    """A ``rr.RecordingStream`` attached to the chosen sinks; flushed and closed on exit.

    Attach the sinks before logging so nothing piles up in memory (docs/ecosystem.md §2.2).
    """
    from gevrm_cli.errors import require_package

    rr = require_package("rerun", "rerun-sdk")
    if not opts.any_chosen:
        raise ConfigError("sinks", "none", "choose --save, --serve, --connect or --spawn")
    rec = rr.RecordingStream(application_id)
    rec.set_sinks(*_sinks(rr, opts), default_blueprint=blueprint)
    if recording_name:
        rec.send_recording_name(recording_name)
    ok = False
    try:
        yield rec
        ok = True
    finally:
        rec.flush()
        rec.disconnect()
        if opts.save is not None:
            tmp = partial_path(Path(opts.save))
            if ok and tmp.exists():
                os.replace(tmp, opts.save)  # no half-written .rrd at the final name
            elif tmp.exists():
                tmp.unlink()


def wait_while_serving(rec: Any, opts: SinkOptions) -> None:
    """Inside ``open_recording``: keep a served recording alive until Ctrl-C (the server dies with its stream)."""
    if not opts.serve:
        return
    import time

    rec.flush()
    with contextlib.suppress(KeyboardInterrupt):
        while True:
            time.sleep(0.5)


__all__ = [
    "DEFAULT_GRPC_PORT",
    "LOOPBACK",
    "SinkOptions",
    "has_display",
    "open_recording",
    "partial_path",
    "resolve",
    "serve_address",
    "serve_url",
    "wait_while_serving",
]
