"""`gevrm metrics` as a new user meets it: each rough edge's one-line error or corrected behaviour."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from metrics_helpers import natural_images, write_generated

from gevrm_cli.cli.app import run
from gevrm_cli.errors import GevrmError
from gevrm_cli.metrics.run import MetricsConfig, Networks, compute_metrics


@pytest.fixture(autouse=True)
def hub(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))  # never read a real cache
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("COLUMNS", "80")  # rich's width when stderr is not a terminal


def _err_lines(capsys) -> list[str]:
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]


@pytest.mark.skipif(torch.version.cuda is not None, reason="needs a CPU-only torch build")
def test_cuda_on_cpu_only_torch_is_one_line_before_any_work(tiny_generated, capsys):
    assert run(["metrics", str(tiny_generated), "-m", "ssim", "--device", "cuda"]) == 2
    lines = _err_lines(capsys)
    assert len(lines) == 1 and "device='cuda': this torch" in lines[0] and "CPU-only build" in lines[0]
    assert not (tiny_generated.parent / "goals_metrics.json").exists()


def test_bad_device_string_is_one_line(tiny_generated, capsys):
    assert run(["metrics", str(tiny_generated), "-m", "ssim", "--device", "gpu0"]) == 2
    lines = _err_lines(capsys)
    assert len(lines) == 1 and "not a torch device" in lines[0]


def test_missing_input_does_not_exist(tmp_path, tiny_generated, capsys):
    for missing, args in (
        (tmp_path / "nope.h5", []),
        (tmp_path / "gt_missing", ["--reference", str(tmp_path / "gt_missing")]),
    ):
        first = str(missing) if not args else str(tiny_generated)
        assert run(["metrics", first, *args, "-m", "ssim"]) == 2
        lines = _err_lines(capsys)
        assert lines == [f"error: {missing}: does not exist"]


def test_default_out_says_where_and_merges_metric_sets(tiny_generated, capsys):
    dest = tiny_generated.parent / "goals_metrics.json"
    assert run(["metrics", str(tiny_generated), "-m", "ssim", "--json"]) == 0
    captured = capsys.readouterr()
    assert f"wrote {dest}" in captured.err and json.loads(captured.out)["settings"]["metrics"] == ["ssim"]
    ssim = json.loads(dest.read_text())["metrics"]["ssim"]
    assert run(["metrics", str(tiny_generated), "-m", "psnr"]) == 0
    assert f"wrote {dest} (kept ssim from the earlier run on the same frames)" in capsys.readouterr().err
    data = json.loads(dest.read_text())
    assert list(data["metrics"]) == ["ssim", "psnr"] and data["metrics"]["ssim"] == ssim
    assert data["settings"]["metrics"] == ["ssim", "psnr"] and set(data["settings_by_metric"]) == {
        "ssim",
        "psnr",
    }
    assert {"ssim", "ssim_per_frame", "psnr", "psnr_per_frame"} <= set(data["per_video"][0])
    # A rerun of one metric replaces only that metric.
    assert run(["metrics", str(tiny_generated), "-m", "ssim"]) == 0
    assert "kept psnr" in capsys.readouterr().err
    assert list(json.loads(dest.read_text())["metrics"]) == ["ssim", "psnr"]
    # Other frames scored: the earlier metrics cannot be merged, and the message says they were replaced.
    assert run(["metrics", str(tiny_generated), "-m", "psnr", "--include-cond-frames"]) == 0
    assert "replaced ssim of an earlier run on other inputs/frames" in capsys.readouterr().err
    data = json.loads(dest.read_text())
    assert list(data["metrics"]) == ["psnr"] and data["evaluated_frames"] == 3


def test_explicit_out_is_exactly_this_run(tiny_generated, tmp_path, capsys):
    out = tmp_path / "one.json"
    for m in ("ssim", "psnr"):
        assert run(["metrics", str(tiny_generated), "-m", m, "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().err
    assert list(json.loads(out.read_text())["metrics"]) == ["psnr"]


def test_skip_hash_names_must_be_known_files(tiny_generated, capsys):
    assert run(["metrics", str(tiny_generated), "-m", "ssim", "--unsafe-skip-weight-hashes", "bogus.pt"]) == 2
    lines = _err_lines(capsys)
    assert len(lines) == 1 and "unknown ['bogus.pt']" in lines[0] and "alex.pth" in lines[0]


def test_warnings_are_one_line_each_when_stderr_is_not_a_terminal(tiny_generated, capsys):
    args = ["metrics", str(tiny_generated), "-m", "ssim", "--unsafe-skip-weight-hashes", "alex.pth"]
    assert run(args) == 0
    lines = _err_lines(capsys)
    warning = next(ln for ln in lines if "hash checks skipped" in ln)
    assert len(warning) > 80 and warning.endswith("results using them are marked unverified")


def test_fid_dims_only_checked_when_fid_is_asked(tiny_generated, capsys):
    assert run(["metrics", str(tiny_generated), "-m", "ssim", "--fid-dims", "100"]) == 0
    capsys.readouterr()
    assert run(["metrics", str(tiny_generated), "-m", "fid", "--fid-dims", "100"]) == 2
    assert "fid_dims=100: must be one of (64, 192, 768, 2048)" in capsys.readouterr().err


def test_caption_says_1_condition_frame(tiny_generated, capsys):
    assert run(["metrics", str(tiny_generated), "-m", "psnr"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "1 condition frame excluded" in text and "condition frames" not in text


def test_fvd_too_short_suggests_include_cond_frames_only_when_it_helps(tmp_path, rng):
    net = Networks(fvd=lambda v: torch.zeros(v.shape[0], 400))

    def err(frames: int, cond: int) -> str:
        v = natural_images(rng, 2 * frames, 16, 16).reshape(2, frames, 16, 16, 3)
        path = write_generated(tmp_path / f"g{frames}.h5", v, v.copy(), condition_frames=cond)
        with pytest.raises(GevrmError, match="FVD needs 16-frame clips") as e:
            compute_metrics(MetricsConfig(generated=path, metrics=("fvd",), force=True), networks=net)
        return str(e.value)

    assert "--include-cond-frames or --short-clips pad" in err(
        17, 2
    )  # 15 scored, 17 with the condition frames
    msg = err(9, 1)  # 8 scored, 9 in all: only padding can reach 16
    assert "--include-cond-frames" not in msg and "--short-clips pad" in msg


def test_missing_weights_come_before_the_sample_floor(tiny_generated, tmp_path, capsys):
    # 8 FID frames is below the floor of 50, but the missing file is what the user must fix first.
    assert run(["metrics", str(tiny_generated), "-m", "fid", "--weights-dir", str(tmp_path / "none")]) == 2
    lines = _err_lines(capsys)
    assert len(lines) == 1 and "pt_inception-2015-12-05-6726825d.pth: weights not found" in lines[0]


def test_fvd_protocol_option_reaches_the_result(tmp_path, rng, capsys):
    v = np.stack([np.full((16, 16, 16, 3), i, np.uint8) for i in (0, 2)])
    write_generated(tmp_path / "g.h5", v, v + 1, condition_frames=0)
    assert run(["metrics", str(tmp_path / "g.h5"), "-m", "fvd", "--fvd-protocol", "videogpt", "--force"]) == 2
    # No detector here: the error names the file the videogpt protocol needs.
    assert "i3d_pretrained_400.pt (from Google Drive" in capsys.readouterr().err
