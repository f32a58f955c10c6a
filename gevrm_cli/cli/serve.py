"""`gevrm serve`: a gevrm policy behind a websocket with the openpi protocol (for robots and remote evals).

gevrm serve --policy gevrm --checkpoint gevrm.yaml --port 8000
gevrm serve --policy random --port 0          # any free port; the URL is printed
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from gevrm_cli.cli.console import err


def serve(
    policy: Annotated[
        str,
        typer.Option("--policy", "-p", help="gevrm, random, or module:Class (not the privileged expert)."),
    ] = "gevrm",
    checkpoint: Annotated[
        Optional[str],
        typer.Option("--checkpoint", help="Policy checkpoint, or a gevrm YAML (planner + policy)."),
    ] = None,
    port: Annotated[int, typer.Option("--port", min=0, max=65535, help="TCP port (0: any free one).")] = 8000,
    bind: Annotated[
        Optional[str],
        typer.Option("--bind", help="Address to listen on (default 127.0.0.1; 0.0.0.0 exposes it)."),
    ] = None,
    device: Annotated[str, typer.Option("--device", help="torch device for learned policies.")] = "cpu",
) -> None:
    """Serve a policy over a websocket with the openpi protocol (msgpack + numpy arrays).

    Each client (openpi_client.WebsocketClientPolicy, or `gevrm eval --policy ws://HOST:PORT`) gets the
    metadata on connect, then sends observations ("observation/rgb_static", "observation/robot_obs",
    "prompt", ...) and receives {"actions": (1, 7)}. A malformed request is answered with an error
    message and the server keeps serving. Listens on 127.0.0.1 unless --bind says otherwise.

    Examples:
      gevrm serve --policy gevrm --checkpoint gevrm.yaml --port 8000
      gevrm eval --policy ws://127.0.0.1:8000 --chains 10 --perturb rotation --paired
    """
    from gevrm_cli.evaluation.policy_loader import load_policy, policy_identity
    from gevrm_cli.evaluation.server import PolicyServer
    from gevrm_cli.viz.sinks import serve_address

    host = serve_address(bind)
    ident: dict = {}

    def make() -> object:
        p = load_policy(policy, checkpoint, device)
        if not ident:  # hash the checkpoint once, not per connection
            ident.update(policy_identity(p, policy, checkpoint))
        return p

    server = PolicyServer(make, host=host, port=port)
    server.metadata["policy"] = ident
    server.bind()
    err.print(f"serving {policy} on {server.url} (openpi websocket protocol); Ctrl-C stops", highlight=False)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        server.shutdown()
    err.print(
        f"served {server.requests} requests on {server.connections} connections ({server.errors} errors)",
        highlight=False,
    )
