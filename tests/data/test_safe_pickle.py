"""The restricted unpickler lets plain data through and refuses everything else."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from gevrm_cli.data.safe_pickle import load_npy, load_pickle, loads
from gevrm_cli.errors import UnsafePickleError


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch /tmp/gevrm_pwned",))


def test_plain_data_round_trips(tmp_path: Path) -> None:
    data = {
        "a": [1, 2.5, "x", None, (3, 4)],
        "arr": np.arange(6, dtype=np.float32).reshape(2, 3),
        "s": {1, 2},
    }
    (tmp_path / "d.pkl").write_bytes(pickle.dumps(data, protocol=4))
    got = load_pickle(tmp_path / "d.pkl")
    np.testing.assert_array_equal(got["arr"], data["arr"])
    assert got["a"] == data["a"] and got["s"] == data["s"]
    np.save(tmp_path / "d.npy", data, allow_pickle=True)
    assert load_npy(tmp_path / "d.npy")["a"] == data["a"]


def test_malicious_pickle_is_refused(tmp_path: Path) -> None:
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"x": _Evil()}))
    with pytest.raises(UnsafePickleError, match=r"evil\.pkl: pickle refused: it imports posix\.system"):
        load_pickle(tmp_path / "evil.pkl")
    np.save(tmp_path / "evil.npy", np.array([_Evil()], dtype=object), allow_pickle=True)
    with pytest.raises(UnsafePickleError):
        load_npy(tmp_path / "evil.npy")
    assert not Path("/tmp/gevrm_pwned").exists()


def test_custom_class_is_refused() -> None:
    from collections import Counter

    with pytest.raises(UnsafePickleError, match="collections.Counter"):
        loads(pickle.dumps(Counter("ab")))
