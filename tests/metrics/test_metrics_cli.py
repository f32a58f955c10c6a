"""`gevrm metrics` end to end on tiny files built in code."""

from __future__ import annotations

import json

import cv2
import h5py
import numpy as np
import pytest
import torch
from metrics_helpers import add_noise, natural_images

from gevrm_cli.cli.app import run
from gevrm_cli.metrics.fid import random_fid_inception
from gevrm_cli.metrics.lpips import random_lpips
from gevrm_cli.metrics.ssim_psnr import psnr_uint8, ssim_uint8
from gevrm_cli.metrics.weights import ALEXNET, FID_INCEPTION, LPIPS_ALEX_LIN


@pytest.fixture
def hub(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))  # never read a real cache


def test_ssim_psnr_end_to_end(tiny_generated, capsys, hub):
    assert run(["metrics", str(tiny_generated), "--metrics", "ssim,psnr", "--per-timestep"]) == 0
    captured = capsys.readouterr()
    assert "SSIM (↑)" in captured.out and "PSNR (↑)" in captured.out and "N = 4 videos" in captured.out
    data = json.loads((tiny_generated.parent / "goals_metrics.json").read_text())
    assert data["n_videos"] == 4 and data["evaluated_frames"] == 2 and data["resolution"] == [32, 32]
    with h5py.File(tiny_generated) as f:
        g, r = (
            torch.from_numpy(f["generated"][:, 1:].reshape(-1, 32, 32, 3)),
            torch.from_numpy(f["reference"][:, 1:].reshape(-1, 32, 32, 3)),
        )
    assert data["metrics"]["ssim"]["mean"] == pytest.approx(ssim_uint8(g, r).mean().item())
    assert data["metrics"]["psnr"]["mean"] == pytest.approx(psnr_uint8(g, r).mean().item())
    assert len(data["metrics"]["psnr"]["per_timestep"]["mean"]) == 2
    assert data["settings"]["exclude_cond_frames"] is True and data["lossy_inputs"] == []
    assert "git" in data["meta"]


def test_json_flag_and_include_cond_frames(tiny_generated, tmp_path, capsys, hub):
    out = tmp_path / "m.json"
    assert (
        run(
            [
                "metrics",
                str(tiny_generated),
                "-m",
                "psnr",
                "--include-cond-frames",
                "--json",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    data = json.loads(capsys.readouterr().out)
    assert data["evaluated_frames"] == 3 and json.loads(out.read_text())["metrics"] == data["metrics"]
    # The identical condition frame now counts, at the 100 dB cap.
    assert data["per_video"][0]["psnr_per_frame"][0] == 100.0


def _write_random_weights(folder):
    folder.mkdir()
    torch.save(random_fid_inception(0).state_dict(), folder / FID_INCEPTION.filename)
    lp = random_lpips(0).state_dict()
    torch.save({k: v for k, v in lp.items() if k.startswith("features.")}, folder / ALEXNET.filename)
    torch.save({k: v for k, v in lp.items() if k.startswith("lin")}, folder / LPIPS_ALEX_LIN.filename)


def test_fid_lpips_with_random_weights_need_the_explicit_test_switch(tiny_generated, tmp_path, capsys, hub):
    wd = tmp_path / "weights"
    _write_random_weights(wd)
    args = [
        "metrics",
        str(tiny_generated),
        "-m",
        "fid,lpips,ssim",
        "--weights-dir",
        str(wd),
        "--fid-dims",
        "64",
        "--force",
    ]
    assert run(args) == 2  # wrong hashes are refused...
    assert "does not start with 6726825d" in capsys.readouterr().err
    # ...a file not named keeps its check (alex.pth has a published SHA-256)...
    named = [FID_INCEPTION.filename, ALEXNET.filename]
    assert run([*args, "--unsafe-skip-weight-hashes", ",".join(named)]) == 2
    assert "alex.pth: SHA-256" in capsys.readouterr().err
    # ...unless it is named too, and then every skipped file is recorded.
    assert run([*args, "--unsafe-skip-weight-hashes", ",".join([*named, LPIPS_ALEX_LIN.filename])]) == 0
    captured = capsys.readouterr()
    assert "unverified" in captured.err and "FID (↓)" in captured.out
    data = json.loads((tiny_generated.parent / "goals_metrics.json").read_text())
    assert [w["verified"] for w in data["weights"]["fid"] + data["weights"]["lpips"]] == [False, False, False]
    assert data["metrics"]["fid"]["n"] == 8 and data["metrics"]["lpips"]["mean"] > 0
    assert any("fid: N = 8 frames" in w for w in data["warnings"])


def test_missing_weights_is_one_line(tiny_generated, tmp_path, capsys, hub):
    assert run(["metrics", str(tiny_generated), "-m", "lpips", "--weights-dir", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip()
    assert "alexnet-owt-7be5be79.pth: weights not found" in err and "download.pytorch.org" in err


def _write_png_folder(folder, imgs):
    folder.mkdir()
    for i, im in enumerate(imgs):
        cv2.imwrite(str(folder / f"goal_{i:03d}.png"), im[:, :, ::-1])


def test_image_folders_and_input_errors(tmp_path, rng, capsys, hub):
    ref = natural_images(rng, 3, 32, 32)
    _write_png_folder(tmp_path / "gt", ref)
    _write_png_folder(tmp_path / "gen", add_noise(ref, 0.1, rng))
    out = tmp_path / "r.json"
    assert (
        run(
            [
                "metrics",
                str(tmp_path / "gen"),
                "--reference",
                str(tmp_path / "gt"),
                "-m",
                "ssim,psnr",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert (
        data["n_videos"] == 3
        and data["frames_per_video"] == 1
        and data["inputs"]["generated"]["kind"] == "images"
    )
    _write_png_folder(tmp_path / "few", ref[:2])
    assert run(["metrics", str(tmp_path / "gen"), "--reference", str(tmp_path / "few"), "-m", "ssim"]) == 2
    assert "counts must match" in capsys.readouterr().err
    _write_png_folder(tmp_path / "big", natural_images(rng, 3, 40, 32))
    assert run(["metrics", str(tmp_path / "gen"), "--reference", str(tmp_path / "big"), "-m", "ssim"]) == 2
    assert "shapes must match" in capsys.readouterr().err
    assert (
        run(["metrics", str(tmp_path / "gen"), "--reference", str(tmp_path / "gt"), "-m", "ssim,bogus"]) == 2
    )
    assert "unknown ['bogus']" in capsys.readouterr().err


def test_non_uint8_and_lossy_video_inputs(tmp_path, rng, capsys, hub):
    bad = tmp_path / "float.h5"
    with h5py.File(bad, "w") as f:
        f.attrs["format"] = "gevrm-generated"
        f["generated"] = np.zeros((2, 2, 16, 16, 3), np.float32)
        f["reference"] = np.zeros((2, 2, 16, 16, 3), np.float32)
    assert run(["metrics", str(bad), "-m", "ssim"]) == 2
    assert "expected uint8" in capsys.readouterr().err.replace("\n", " ")
    vids = natural_images(rng, 2 * 4, 32, 32).reshape(2, 4, 32, 32, 3)
    for name in ("gen", "gt"):
        (tmp_path / name).mkdir()
        for i, v in enumerate(vids):
            w = cv2.VideoWriter(
                str(tmp_path / name / f"v{i}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 5, (32, 32)
            )
            for frame in v:
                w.write(np.ascontiguousarray(frame[:, :, ::-1]))
            w.release()
    out = tmp_path / "v.json"
    assert (
        run(
            [
                "metrics",
                str(tmp_path / "gen"),
                "--reference",
                str(tmp_path / "gt"),
                "-m",
                "psnr",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    assert "lossy input" in capsys.readouterr().err
    data = json.loads(out.read_text())
    assert data["frames_per_video"] == 4 and data["lossy_inputs"][0].startswith("generated: .mp4")
