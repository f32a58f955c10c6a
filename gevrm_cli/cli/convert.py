"""`gevrm convert X.h5 --out Y.h5 --codec gzip`: the same dataset with another camera codec."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from gevrm_cli.cli.console import err, human_bytes, kv_table, out, progress
from gevrm_cli.cli.options import DataArg, JsonOpt, OverwriteOpt


def convert(
    src: DataArg,
    out_path: Annotated[
        Path, typer.Option("--out", "-o", help="Output .h5 file (written as .partial, renamed at the end).")
    ],
    codec: Annotated[
        str,
        typer.Option(
            "--codec", help="Camera storage: gzip|none|lz4|zstd|lzf (lossless filters), jpeg or png."
        ),
    ],
    jpeg_quality: Annotated[
        int, typer.Option("--jpeg-quality", min=1, max=100, help="JPEG quality for --codec jpeg.")
    ] = 95,
    chunk_frames: Annotated[
        Optional[int],
        typer.Option(
            "--chunk-frames", min=1, help="Frames per HDF5 chunk (lossless codecs; default: the source's)."
        ),
    ] = None,
    verify: Annotated[
        bool,
        typer.Option(
            "--verify", help="Reopen the output and compare every array with the source before renaming."
        ),
    ] = False,
    overwrite: OverwriteOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Re-encode a dataset's cameras with another codec, keeping everything else.

    gzip, none, jpeg and png outputs open in plain h5py, HDFView or robomimic loaders without
    hdf5plugin (arrays stored with a filter get gzip, or the chosen lossless filter).

    Examples:
        gevrm convert calvin_d.h5 --out calvin_d_portable.h5 --codec gzip --verify
        gevrm convert bridge.h5 --out bridge_small.h5 --codec jpeg --jpeg-quality 90
        gevrm convert calvin_d.h5 --out calvin_d_c8.h5 --codec lz4 --chunk-frames 8
    """
    from gevrm_cli.data.convert import convert_dataset
    from gevrm_cli.utils import to_json_text

    with progress("frames", enabled=not as_json) as p:
        s = convert_dataset(
            src,
            out_path,
            codec,
            jpeg_quality=jpeg_quality,
            chunk_frames=chunk_frames,
            overwrite=overwrite,
            verify=verify,
            created_by="gevrm " + " ".join(sys.argv[1:]),
            progress=p,
        )
    if as_json:
        print(to_json_text(s))
        return
    rows = {
        "output": s["out"],
        "codec": f"{s['from_codec'] or '?'} → {s['codec']}"
        + (f" ({s['chunk_frames']} frames per chunk)" if s["chunk_frames"] else ""),
        "cameras": ", ".join(s["cameras"]) or "none",
        "size": f"{human_bytes(s['bytes_in'])} → {human_bytes(s['bytes_out'])}",
        "plugins needed": ", ".join(s["plugins_needed"]) or "none (any HDF5 tool reads it)",
        "time": f"{s['seconds']:.1f} s",
    }
    if s["verified"] is not None:
        psnr = s["verified"]["psnr"]
        lossy = s["codec"] == "jpeg"
        rows["verified"] = (
            "every array equals the source"
            if not lossy
            else "arrays equal; camera PSNR " + ", ".join(f"{k} {v:.1f} dB" for k, v in psnr.items())
        )
    out.print(kv_table("convert", rows))
    if s["plugins_needed"]:
        err.print(
            "[yellow]note:[/yellow] plain h5py needs `import hdf5plugin` before opening this file",
            highlight=False,
        )
