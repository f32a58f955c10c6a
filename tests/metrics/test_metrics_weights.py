"""Weight lookup: search order, the missing-weights message, hash checks, download to a temp name."""

from __future__ import annotations

import dataclasses
import hashlib

import pytest

from gevrm_cli.errors import GevrmError, MissingWeightsError
from gevrm_cli.metrics import weights as W


@pytest.fixture
def hub(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    return tmp_path / "torch_home" / "hub" / "checkpoints"


def test_missing_weights_message_names_file_folders_and_url(tmp_path, hub):
    with pytest.raises(MissingWeightsError) as e:
        W.find_weights(W.FID_INCEPTION, tmp_path / "mine")
    msg = str(e.value)
    assert msg.startswith("pt_inception-2015-12-05-6726825d.pth: weights not found")
    assert str(tmp_path / "mine") in msg and str(hub) in msg
    assert W.FID_INCEPTION.url in msg and "--weights-dir" in msg and "--download" in msg


def test_weights_dir_is_searched_before_the_hub_cache(tmp_path, hub):
    spec = dataclasses.replace(W.LPIPS_ALEX_LIN, sha256=None, package_files=())
    (tmp_path / "mine").mkdir()
    hub.mkdir(parents=True)
    (tmp_path / "mine" / "alex.pth").write_bytes(b"mine")
    (hub / "alex.pth").write_bytes(b"hub")
    assert W.find_weights(spec, tmp_path / "mine").path == tmp_path / "mine" / "alex.pth"
    assert W.find_weights(spec, None).path == hub / "alex.pth"


def test_hash_checks_full_and_prefix(tmp_path, hub):
    (tmp_path / "alex.pth").write_bytes(b"not the lpips weights")
    with pytest.raises(GevrmError, match="does not match the published df73285e35b2"):
        W.find_weights(W.LPIPS_ALEX_LIN, tmp_path)
    (tmp_path / W.FID_INCEPTION.filename).write_bytes(b"random")
    with pytest.raises(GevrmError, match="does not start with 6726825d"):
        W.find_weights(W.FID_INCEPTION, tmp_path)
    rw = W.find_weights(W.FID_INCEPTION, tmp_path, verify=False)  # the explicit, recorded opt-out
    assert rw.verified is False and rw.to_dict()["verified"] is False
    good = b"payload"
    spec = dataclasses.replace(W.FID_INCEPTION, sha256_prefix=hashlib.sha256(good).hexdigest()[:8])
    (tmp_path / W.FID_INCEPTION.filename).write_bytes(good)
    assert W.find_weights(spec, tmp_path).verified is True


def test_download_is_opt_in_checked_and_atomic(tmp_path, hub):
    src = tmp_path / "server.bin"
    src.write_bytes(b"weights!")
    digest = hashlib.sha256(b"weights!").hexdigest()
    spec = W.WeightSpec("w.pth", src.as_uri(), sha256=digest)
    dest = tmp_path / "wd"
    with pytest.raises(MissingWeightsError):
        W.find_weights(spec, dest)  # no --download: never fetched
    rw = W.find_weights(spec, dest, download=True)
    assert rw.path == dest / "w.pth" and rw.verified and rw.path.read_bytes() == b"weights!"
    bad = W.WeightSpec("v.pth", src.as_uri(), sha256="0" * 64)
    with pytest.raises(GevrmError, match="does not match"):
        W.find_weights(bad, dest, download=True)
    assert sorted(p.name for p in dest.iterdir()) == ["w.pth"]  # no partial or wrong file left behind
