"""Check that the real LeRobot library loads what `gevrm export lerobot` writes.

Run by hand, not by the test suite (which must not need lerobot). Two Python environments take
part: gevrm's own (builds a small CALVIN-style gevrm dataset, exports it, dumps the expected
arrays to an .npz) and a throwaway one with LeRobot (loads the export with ``LeRobotDataset`` and
compares every frame with the .npz, plus action chunks and frame stacks through
``delta_timestamps`` at the episode edges). This script runs in the LeRobot one and calls itself in
gevrm's for the first half.

Make the LeRobot environment (outside the repo; torch from the local CPU wheel, never PyPI's):

    python3.11 -m venv /tmp/lrv
    /tmp/lrv/bin/pip install torch==2.13.0
    /tmp/lrv/bin/pip install --no-deps lerobot==0.4.4
    /tmp/lrv/bin/pip install "datasets>=4,<5" "huggingface-hub>=0.34.2,<0.36" "av>=15,<16" \
        "accelerate>=1.10,<2" "draccus==0.10.0" "einops>=0.8,<0.9" "deepdiff>=7.0.1,<9" \
        "jsonlines>=4,<5" "packaging>=24.2,<26" "termcolor>=2.4,<4" "imageio>=2.34,<3"

``--no-deps`` because lerobot 0.4.4 pins ``torch<2.11`` and ``torchvision``; the list is the part
of its requirements that ``lerobot.datasets`` imports (no wandb, rerun, diffusers, gymnasium,
torchcodec), and pip's resolver warning about the torch pin is expected.

PyPI's torchvision does not import beside this torch, so it is not installed: the script puts a
minimal ``torchvision`` stub on ``sys.path`` (a temporary folder) with only what lerobot 0.4.4
uses here: ``set_video_backend`` and ``io.VideoReader``, the latter re-implemented on PyAV as
torchvision's own pyav backend does it (seek back to the keyframe, decode forward, RGB frames with
their pts), which is what LeRobot's ``video_backend="pyav"`` decodes through; ``transforms`` only
needs to import. The check also decodes every video front to back with PyAV directly and demands
that LeRobot's frame for each row be exactly the file's frame at that row.

Run it (from the repository root):

    /tmp/lrv/bin/python bench/check_lerobot_export.py --gevrm-python .venv/bin/python

``--h5 X.h5`` checks the export of an existing gevrm file instead of the synthetic one;
``--video-codec vp09`` exports VP9 instead of MPEG-4 Part 2; ``--roll-files`` gives every episode
its own data and video file (LeRobot's file rollover, normally at 100/200 MB);
``--work DIR`` keeps the files (default: a temporary folder). Exit status 0 when everything
matched, 1 on any mismatch (each one printed), with a one-line summary either way.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PSNR_MIN = 30.0  # dB over each camera's frames (MSE of all of them): the video codec's tolerance


# ---------------------------------------------------------------- gevrm side (gevrm's venv)


def frame_tasks_reference(starts: np.ndarray, ends: np.ndarray, anns: list[str], n: int) -> list[str]:
    """Each dataset row's instruction, computed independently of the exporter: the covering
    language window that starts last, "" where none covers the row."""
    out = [""] * n
    best = np.full(n, -1)
    for s, e, a in zip(starts.tolist(), ends.tolist(), anns):
        for r in range(s, e):
            if s > best[r]:
                out[r], best[r] = a, s
    return out


def make(work: Path, h5: Path | None, codec: str, roll: bool) -> None:
    """Build (or take) a gevrm file, export it with the CLI, dump the expected values."""
    from gevrm_cli.data.export_lerobot import SKIPPED_KEYS
    from gevrm_cli.data.reader import open_dataset

    if h5 is None:
        from gevrm_cli.data.ingest.calvin import CalvinOptions, ingest_calvin
        from gevrm_cli.testing.calvin import make_calvin_split

        split = make_calvin_split(work / "calvin" / "training")
        h5 = work / "calvin.h5"
        ingest_calvin(split, CalvinOptions(out=h5, overwrite=True))
    out = work / "lerobot"
    cmd = [sys.executable, "-m", "gevrm_cli", "export", "lerobot", str(h5), "--out", str(out), "--overwrite"]
    cmd += ["--video-codec", codec]
    if roll:
        # Every episode in its own data and video file (as if each one filled the size limit),
        # the exporter's limits in info.json unchanged; the CLI runs in this process to see the patch.
        from gevrm_cli.cli.app import run
        from gevrm_cli.data import export_lerobot as ex

        ex._Files.room_for = lambda self, nbytes: self.bytes == 0  # type: ignore[method-assign]
        if run(cmd[3:]) != 0:
            raise SystemExit(1)
    else:
        subprocess.run(cmd, check=True)
    with open_dataset(h5) as ds:
        n = ds.n_frames
        lang = ds.lang
        exp: dict[str, Any] = {
            "episode_lengths": ds.episode_lengths,
            "episode_index": np.repeat(np.arange(ds.n_episodes), ds.episode_lengths),
            "frame_index": np.concatenate([np.arange(x) for x in ds.episode_lengths]),
            "fps": np.float64(ds.fps),
            "task": np.array(frame_tasks_reference(lang.start, lang.end, lang.ann, n)),
            "cameras": np.array(ds.cameras),
        }
        state = next((k for k in ("state", "robot_obs") if k in ds.keys), None)
        names = {"actions": "action", **({state: "observation.state"} if state else {})}
        names |= {k: k for k in ds.keys if k not in names and k not in SKIPPED_KEYS}
        exp["lowdim"] = np.array(list(names.values()))
        for k, lk in names.items():
            a = ds.read(k)
            exp[f"x/{lk}"] = a.astype(np.float32) if np.issubdtype(a.dtype, np.floating) else a
        # The exporter's documented timestamps: the source's, else frame_index / fps, as float32.
        ts = ds.read("timestamp") if "timestamp" in ds.keys else exp["frame_index"] / ds.fps
        exp["timestamp"] = ts.astype(np.float32)
        for c in ds.cameras:
            exp[f"cam/{c}"] = ds.read_frames(c, 0, n)
    np.savez(work / "expected.npz", **exp)


# ------------------------------------------------------------- LeRobot side (LeRobot's venv)


STUB_IO = '''"""torchvision.io.VideoReader's pyav path on PyAV, which is all lerobot's "pyav" backend uses."""
import av
import torch


class VideoReader:
    def __init__(self, path, stream="video"):
        self.container = av.open(str(path))
        self._stream = self.container.streams.video[0]
        self._c = self.container.decode(video=0)

    def seek(self, time_s, keyframes_only=False):
        # torchvision seeks backward to the keyframe at or before time_s and decodes on from there
        offset = int(round(time_s / self._stream.time_base))
        self.container.seek(offset, backward=True, any_frame=False, stream=self._stream)
        self._c = self.container.decode(video=0)
        return self

    def __iter__(self):
        return self

    def __next__(self):
        frame = next(self._c)
        pts = float(frame.pts * frame.time_base)
        return {"data": torch.as_tensor(frame.to_rgb().to_ndarray()).permute(2, 0, 1), "pts": pts}
'''


def stub_torchvision(root: Path) -> None:
    """A ``torchvision`` package with only what lerobot 0.4.x touches on this path:
    ``set_video_backend`` and ``io.VideoReader`` (on PyAV, as torchvision's pyav backend), and a
    ``transforms`` module whose classes raise if used (they are only used for image features
    stored as PIL images and for user-supplied transforms, neither of which occurs here)."""
    pkg = root / "torchvision"
    (pkg / "transforms").mkdir(parents=True, exist_ok=True)
    (pkg / "__init__.py").write_text(
        '"""Stub for bench/check_lerobot_export.py."""\n__version__ = "0.0.0+stub"\n'
        "from . import io, transforms  # noqa: F401\n"
        "def set_video_backend(backend):\n"
        "    if backend != 'pyav':\n"
        "        raise RuntimeError(f'torchvision stub: only the pyav backend, not {backend!r}')\n"
    )
    (pkg / "io.py").write_text(STUB_IO)
    (pkg / "transforms" / "__init__.py").write_text(
        "class _Missing:\n"
        "    def __init__(self, *a, **k):\n"
        "        raise RuntimeError('torchvision stub: transforms are not available in this check')\n"
        "def __getattr__(name):\n"
        "    return type(name, (_Missing,), {})\n"
    )
    sys.path.insert(0, str(root))


def sequential_decode(meta: Any, key: str) -> dict[tuple[int, int], np.ndarray]:
    """(episode, frame_index) → RGB frame, decoding each video file front to back with PyAV (no
    seeking, no timestamps) and cutting it at the episode table's from_timestamp."""
    import av

    files: dict[Path, list[np.ndarray]] = {}
    out = {}
    for ep in range(meta.total_episodes):
        path = meta.root / meta.get_video_file_path(ep, key)
        if path not in files:
            with av.open(str(path)) as cont:
                files[path] = [f.to_rgb().to_ndarray() for f in cont.decode(video=0)]
        row = meta.episodes[ep]
        first = round(row[f"videos/{key}/from_timestamp"] * meta.fps)
        for fi in range(int(row["length"])):
            out[(ep, fi)] = files[path][first + fi]
    return out


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 10 * np.log10(255.0**2 / max(mse, 1e-12))


def check(work: Path, rolled: bool = False) -> int:
    stub_torchvision(work / "stubs")
    import lerobot
    import torch
    from lerobot.datasets import utils as lr_utils
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.video_utils import get_video_info

    exp = dict(np.load(work / "expected.npz"))
    root = work / "lerobot"
    bad: list[str] = []

    def expect(ok: bool, what: str) -> None:
        if not ok:
            bad.append(what)
            print(f"MISMATCH: {what}")

    meta = LeRobotDatasetMetadata("gevrm/check", root=root)
    ds = LeRobotDataset("gevrm/check", root=root, video_backend="pyav")
    n = int(exp["episode_lengths"].sum())
    expect(ds.num_frames == n, f"num_frames {ds.num_frames} != {n}")
    expect(ds.num_episodes == len(exp["episode_lengths"]), f"num_episodes {ds.num_episodes}")
    expect(meta.total_frames == n and meta.total_episodes == len(exp["episode_lengths"]), "meta totals")
    expect(ds.fps == float(exp["fps"]), f"fps {ds.fps} != {exp['fps']}")
    lengths = [int(e["length"]) for e in meta.episodes]
    expect(lengths == exp["episode_lengths"].tolist(), f"episode lengths {lengths}")
    lowdim = [str(k) for k in exp["lowdim"]]
    cams = [f"observation.images.{c}" for c in exp["cameras"]]
    expect(set(lowdim + cams) <= set(ds.features), f"features {sorted(ds.features)}")
    expect(sorted(meta.video_keys) == sorted(cams), f"video keys {meta.video_keys}")
    expect(meta.stats is not None and set(meta.stats) == set(meta.features), "stats.json features")
    want_tasks = sorted(set(exp["task"].tolist()))
    expect(sorted(meta.tasks.index) == want_tasks, f"tasks {sorted(meta.tasks.index)} != {want_tasks}")
    if rolled:
        n_files = len({(int(e["data/chunk_index"]), int(e["data/file_index"])) for e in meta.episodes})
        expect(n_files == meta.total_episodes, f"--roll-files: {n_files} data files")
        for c in cams:
            paths = {meta.get_video_file_path(e, c) for e in range(meta.total_episodes)}
            expect(len(paths) == meta.total_episodes, f"--roll-files: {len(paths)} {c} files")
    # info.json against what LeRobot's own writer would put there.
    template = lr_utils.create_empty_dataset_info("v3.0", int(meta.fps), {}, use_videos=bool(cams))
    expect(set(meta.info) == set(template), f"info.json keys differ: {set(meta.info) ^ set(template)}")
    for k in ("chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path"):
        expect(meta.info.get(k) == template[k], f"info.json {k} {meta.info.get(k)!r} != {template[k]!r}")
    for k, spec in lr_utils.DEFAULT_FEATURES.items():
        got = meta.features.get(k, {})
        expect(
            got.get("dtype") == spec["dtype"] and tuple(got.get("shape", ())) == tuple(spec["shape"]),
            f"feature {k} {got} != {spec}",
        )
    for c in cams:
        written = meta.info["features"][c]["info"]
        probed = get_video_info(root / meta.get_video_file_path(0, c))
        expect(written == probed, f"{c} info {written} != what LeRobot reads from the file {probed}")

    max_diff = {k: 0.0 for k in lowdim}
    min_psnr = {c: np.inf for c in cams}
    ts_err = 0.0
    sq_err = {c: 0.0 for c in cams}
    reference = {c: sequential_decode(meta, c) for c in cams}
    decode_diff = {c: 0 for c in cams}
    for i in range(n):
        item = ds[i]
        for k in lowdim:
            got = item[k].numpy()
            want = exp[f"x/{k}"][i]
            expect(got.dtype == want.dtype, f"{k}[{i}] dtype {got.dtype} != {want.dtype}")
            d = float(np.max(np.abs(got.astype(np.float64) - want.astype(np.float64)), initial=0.0))
            max_diff[k] = max(max_diff[k], d)
        for key, want in (("episode_index", exp["episode_index"][i]), ("frame_index", exp["frame_index"][i])):
            expect(int(item[key]) == int(want), f"{key}[{i}] {int(item[key])} != {int(want)}")
        expect(int(item["index"]) == i, f"index[{i}] {int(item['index'])}")
        expect(item["timestamp"].dtype == torch.float32, f"timestamp dtype {item['timestamp'].dtype}")
        ts_err = max(ts_err, abs(float(item["timestamp"]) - float(exp["timestamp"][i])))
        expect(item["task"] == str(exp["task"][i]), f"task[{i}] {item['task']!r} != {str(exp['task'][i])!r}")
        for c, cam in zip(cams, exp["cameras"]):
            img = item[c]
            expect(img.dtype == torch.float32 and img.ndim == 3 and img.shape[0] == 3, f"{c} {img.shape}")
            got = (img.permute(1, 2, 0).numpy() * 255).round().clip(0, 255).astype(np.uint8)
            want = exp[f"cam/{cam}"][i]
            expect(got.shape == want.shape, f"{c}[{i}] shape {got.shape} != {want.shape}")
            if got.shape == want.shape:
                min_psnr[c] = min(min_psnr[c], psnr(got, want))
                sq_err[c] += float(np.sum((got.astype(np.float64) - want) ** 2))
            # The frame LeRobot picked for this row's timestamp is the row's frame in the file.
            ep, fi = int(exp["episode_index"][i]), int(exp["frame_index"][i])
            ref = reference[c][(ep, fi)]
            decode_diff[c] = max(decode_diff[c], int(np.abs(got.astype(int) - ref).max()))
    for k, d in max_diff.items():
        expect(d == 0.0, f"{k}: max |diff| {d:g}")
    expect(ts_err == 0.0, f"timestamps: max |diff| {ts_err:g}")
    cam_psnr = {}
    for c, cam in zip(cams, exp["cameras"]):
        mse = sq_err[c] / exp[f"cam/{cam}"].size
        cam_psnr[c] = 10 * np.log10(255.0**2 / max(mse, 1e-12))
        expect(cam_psnr[c] >= PSNR_MIN, f"{c}: PSNR {cam_psnr[c]:.2f} dB < {PSNR_MIN}")
        expect(decode_diff[c] == 0, f"{c}: frames differ from the file's own frames by {decode_diff[c]}")

    # A batch through a DataLoader, as training reads them.
    loader = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=False, num_workers=0)
    batch = next(iter(loader))
    expect(torch.equal(batch["action"], torch.from_numpy(exp["x/action"][:16])), "DataLoader batch actions")

    # Action chunks and frame history (delta_timestamps), clamped and padded at episode edges.
    offsets = (-1, 0, 1, 2)
    deltas = [k / ds.fps for k in offsets]
    chunked = LeRobotDataset(
        "gevrm/check", root=root, video_backend="pyav", delta_timestamps={"action": deltas, cams[0]: deltas}
    )
    lengths_arr = exp["episode_lengths"]
    starts = np.concatenate([[0], np.cumsum(lengths_arr)[:-1]])
    rows = sorted({0, 1, int(lengths_arr[0]) - 1, int(lengths_arr[0]), n // 2, n - 2, n - 1})
    for i in rows:
        item = chunked[i]
        ep, fi = int(exp["episode_index"][i]), int(exp["frame_index"][i])
        want_fi = np.clip(fi + np.array(offsets), 0, lengths_arr[ep] - 1)
        want_pad = (fi + np.array(offsets) < 0) | (fi + np.array(offsets) >= lengths_arr[ep])
        expect(
            np.array_equal(item["action"].numpy(), exp["x/action"][starts[ep] + want_fi]),
            f"delta_timestamps action chunk at row {i}",
        )
        expect(np.array_equal(item["action_is_pad"].numpy(), want_pad), f"action_is_pad at row {i}")
        imgs = (item[cams[0]].permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
        ref = np.stack([reference[cams[0]][(ep, int(f))] for f in want_fi])
        expect(np.array_equal(imgs, ref), f"delta_timestamps {cams[0]} frames at row {i}")

    # One episode alone (episodes=[...]): rows re-indexed from 0, video cut at from_timestamp.
    last = len(lengths_arr) - 1
    sub = LeRobotDataset("gevrm/check", root=root, video_backend="pyav", episodes=[last])
    expect(len(sub) == int(lengths_arr[last]), f"episodes=[{last}]: {len(sub)} frames")
    for j in (0, len(sub) - 1):
        item, i = sub[j], int(starts[last]) + j
        expect(int(item["index"]) == i and int(item["episode_index"]) == last, f"episodes=[{last}] row {j}")
        expect(np.array_equal(item["action"].numpy(), exp["x/action"][i]), f"episodes=[{last}] action {j}")
        img = (item[cams[0]].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        expect(np.array_equal(img, reference[cams[0]][(last, j)]), f"episodes=[{last}] frame {j}")

    diffs = ", ".join(f"{k} {d:g}" for k, d in max_diff.items())
    psnrs = ", ".join(
        f"{c.rsplit('.', 1)[1]} {cam_psnr[c]:.2f} dB (worst frame {min_psnr[c]:.2f})" for c in cams
    )
    same = ", ".join(f"{c.rsplit('.', 1)[1]} {d}" for c, d in decode_diff.items())
    status = "OK" if not bad else f"FAILED ({len(bad)} mismatches)"
    print(
        f"{status}: lerobot {lerobot.__version__} LeRobotDataset loaded {ds.num_episodes} episodes / "
        f"{n} frames / {meta.total_tasks} tasks (and {len(rows)} action chunks / frame stacks); max |diff| {diffs}; timestamps {ts_err:g} s; "
        f"episode/frame index and tasks {'equal' if not bad else 'see above'}; PSNR {psnrs}; "
        f"max |diff| to the file's frame at that timestamp {same}"
    )
    return 0 if not bad else 1


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--gevrm-python", default=str(REPO / ".venv" / "bin" / "python"))
    p.add_argument("--h5", type=Path, help="export this gevrm file instead of a synthetic CALVIN one")
    p.add_argument("--work", type=Path, help="keep the files here (default: a temporary folder)")
    p.add_argument("--video-codec", default="mp4v", help="passed to gevrm export lerobot")
    p.add_argument(
        "--roll-files", action="store_true", help="one data and video file per episode (LeRobot's rollover)"
    )
    p.add_argument("--make", type=Path, help=argparse.SUPPRESS)  # the gevrm half, run by the script
    a = p.parse_args()
    if a.make is not None:
        make(a.make, a.h5, a.video_codec, a.roll_files)
        return 0
    with tempfile.TemporaryDirectory(prefix="lerobot_check_") as tmp:
        work = (a.work or Path(tmp)).resolve()
        work.mkdir(parents=True, exist_ok=True)
        cmd = [
            a.gevrm_python,
            str(Path(__file__).resolve()),
            "--make",
            str(work),
            "--video-codec",
            a.video_codec,
        ]
        cmd += ["--roll-files"] if a.roll_files else []
        if a.h5 is not None:
            cmd += ["--h5", str(a.h5.resolve())]
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        if subprocess.run(cmd, env=env).returncode != 0:
            print(f"FAILED: the gevrm half ({' '.join(cmd)}) did not finish")
            return 1
        return check(work, a.roll_files)


if __name__ == "__main__":
    sys.exit(main())
