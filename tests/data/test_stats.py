"""Per-key statistics written at ingest."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from gevrm_cli.data.stats import array_stats, quantiles_linear, sample_rows


@pytest.mark.parametrize("n", [1, 2, 3, 10, 99, 100, 101, 800, 5001])
def test_quantiles_equal_numpys_linear_method_bit_for_bit(n: int) -> None:
    rng = np.random.default_rng(n)
    x = rng.normal(size=(n, 5)) * np.array([1e-3, 1.0, 7.0, 1e3, 0.0])
    x[: n // 3, 2] = 4.0  # ties
    x[n // 2, 4] = np.nan  # a column with a NaN gives NaN, as numpy's does
    qs = (0.0, 0.01, 0.25, 0.5, 0.99, 1.0)
    np.testing.assert_array_equal(quantiles_linear(x, qs), np.quantile(x, list(qs), axis=0))
    st = array_stats(x)
    assert st["count"] == n and np.shape(st["q01"]) == (5,)
    np.testing.assert_array_equal(st["q99"], np.quantile(x, 0.99, axis=0))


@pytest.mark.parametrize(("n", "k"), [(0, 64), (1, 64), (5, 64), (64, 64), (100, 64), (10_000, 64), (7, 3)])
def test_image_statistics_sample_rows(n: int, k: int) -> None:
    want = np.unique(np.linspace(0, n - 1, min(n, k)).astype(int))
    got = sample_rows(n, k)
    np.testing.assert_array_equal(got, want)
    assert len(got) == min(n, k) and (n == 0 or (got[0] == 0 and got[-1] == n - 1))


def test_statistics_do_not_import_numpy_ma() -> None:
    """np.quantile and np.unique import numpy.ma on first use: 22-37 ms of every ingest's
    finalize, while the workers sit idle."""
    code = (
        "import sys, numpy as np; from gevrm_cli.data.stats import array_stats, sample_rows; "
        "array_stats(np.random.rand(50, 3)); sample_rows(500, 64); print('numpy.ma' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
