"""The fast CSV writer writes what pandas writes, byte for byte."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from jaxcutin import io


def _frames():
    rng = np.random.default_rng(3)
    n = 500
    floats = rng.normal(size=n) * 10.0 ** rng.integers(-20, 20, n)
    floats[:8] = [0.0, -0.0, np.nan, np.inf, -np.inf, 1e16, 1e-5, 0.1 + 0.2]
    yield pd.DataFrame({
        "model": rng.choice(["FSM", "RSS", "CC_human_driver"], n),
        "ego_kmh": rng.integers(-5, 130, n),
        "u8": rng.integers(0, 255, n).astype(np.uint8),
        "crash": rng.random(n) < 0.3,
        "x": floats,
        "grid": np.round(rng.integers(0, 30, n) * 0.1, 10),
        "f32": rng.normal(size=n).astype(np.float32),
        "nan_only": np.full(n, np.nan),
    })
    yield pd.DataFrame({"a": [1.5], "b": ["x"]})
    yield pd.DataFrame({"a": np.array([], float), "b": np.array([], int)})
    # pandas' own ways: quoting, missing strings, one column, odd names, other dtypes
    yield pd.DataFrame({"a": ["x,y", 'q"'], "b": [1, 2]})
    yield pd.DataFrame({"a": ["x", None], "b": [1, 2]})
    yield pd.DataFrame({"a": ["", "y"], "b": [1, 2]})
    yield pd.DataFrame({"only": [np.nan, 1.0]})
    yield pd.DataFrame({"a,b": [1], "c": [2]})
    yield pd.DataFrame({"a": pd.array([1, None], dtype="Int64"), "b": [0.5, 1.0]})
    yield pd.DataFrame({"t": pd.to_datetime(["2026-12-16", "2026-12-17"]), "b": [1, 2]})


@pytest.mark.parametrize("df", list(_frames()))
def test_csv_text_is_pandas_to_csv(df):
    assert io.csv_text(df) == df.to_csv(index=False, lineterminator="\n")


def test_write_csv_atomic_writes_it(tmp_path):
    df = next(_frames())
    path = io.write_csv_atomic(df, tmp_path / "x.csv")
    assert path.read_bytes() == df.to_csv(index=False).encode()
    assert path.stat().st_mode & 0o777 == 0o666 & ~io._umask()
