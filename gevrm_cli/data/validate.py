"""``gevrm info --validate``: every chunk decodes and every index is consistent."""

from __future__ import annotations

import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.data.codecs import decode_image
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.progress import Progress, ensure


def validate(ds: GevrmFile, progress: Progress | None = None) -> list[str]:
    """Return a list of problems (empty when the file is sound)."""
    progress = ensure(progress)
    problems: list[str] = []
    n = ds.n_frames
    starts, lengths = ds.episode_starts, ds.episode_lengths
    if len(starts) != len(lengths):
        problems.append("episodes/start and episodes/length differ in length")
    elif len(starts):
        if (
            starts[0] != 0
            or (starts[1:] != starts[:-1] + lengths[:-1]).any()
            or starts[-1] + lengths[-1] != n
        ):
            problems.append("episodes do not tile the frames contiguously")
        if (lengths <= 0).any():
            problems.append("an episode has length <= 0")
    for g in (S.FRAMES, S.CAMERAS):
        for k, d in ds.f[g].items():
            if d.shape[0] != n:
                problems.append(f"{g}/{k} has {d.shape[0]} rows, expected {n}")
    if S.EPISODE in ds.f[S.FRAMES]:
        ep = ds.read(S.EPISODE)
        want = np.repeat(np.arange(len(starts)), lengths) if len(starts) else np.zeros(0)
        if len(ep) == len(want) and not (ep == want).all():
            problems.append("frames/episode disagrees with episodes/start")
    lang = ds.lang
    for i in range(len(lang)):
        e, a, b = int(lang.episode[i]), int(lang.start[i]), int(lang.end[i])
        if not (0 <= e < len(starts)) or not (starts[e] <= a < b <= starts[e] + lengths[e]):
            problems.append(f"lang window {i} [{a}, {b}) is not inside episode {e}")
            if len(problems) > 50:
                break
    total = sum(d.shape[0] for d in ds.f[S.CAMERAS].values()) + len(ds.f[S.FRAMES])
    progress.start(total, "validate")
    for k, d in ds.f[S.FRAMES].items():
        try:
            x = d[...]
            if np.issubdtype(x.dtype, np.floating) and not np.isfinite(x).all():
                problems.append(f"frames/{k} holds NaN or inf")
        except OSError as e:
            problems.append(f"frames/{k}: cannot decode ({e})")
        progress.advance(1)
    for name, d in ds.f[S.CAMERAS].items():
        step = d.chunks[0] if d.chunks else 1
        for i in range(0, d.shape[0], max(64, step)):
            j = min(i + max(64, step), d.shape[0])
            try:
                if d.dtype == np.uint8:
                    d[i:j]
                else:
                    for r in range(i, j):
                        decode_image(d[r])
            except (OSError, ValueError) as e:
                problems.append(f"cameras/{name} rows {i}..{j}: cannot decode ({e})")
            progress.advance(j - i)
    return problems
