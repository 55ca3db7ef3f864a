"""The fast CSV writer writes what pandas writes, byte for byte."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from jaxcutin import io
from jaxcutin._atomic import umask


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
    yield pd.DataFrame({"a": ["x", np.nan, None, pd.NA], "b": [1, 2, 3, 4]})
    yield pd.DataFrame({"a": ["", "y"], "b": [1, 2]})
    yield pd.DataFrame({"a": ["", ""], "b": ["", None]})
    yield pd.DataFrame({"a": ["", "y"], "b": [1, 2]}, dtype="str")
    yield pd.DataFrame({"only": [np.nan, 1.0]})
    yield pd.DataFrame({"a,b": [1], "c": [2]})
    yield pd.DataFrame({np.nan: [1.5], "b": [2]})  # a label that is not text
    yield pd.DataFrame({"a": pd.Series([[1, 2], {"k": 3}], dtype=object), "b": [1, 2]})
    yield pd.DataFrame({"a": pd.array([1, None], dtype="Int64"), "b": [0.5, 1.0]})
    yield pd.DataFrame({"s": pd.array(["x", "y,z", None], dtype="string"), "b": [1, 2, 3]})
    yield pd.DataFrame({"t": pd.to_datetime(["2026-12-16", "2026-12-17"]), "b": [1, 2]})


@pytest.mark.parametrize("df", list(_frames()))
def test_csv_text_is_pandas_to_csv(df):
    assert io.csv_text(df) == df.to_csv(index=False, lineterminator="\n")


def test_text_columns_take_the_fast_path():
    """pandas 3 reads and builds text as its ``str`` extension type; such columns are
    written by the fast path (a results file falling back to pandas cost 5 s a sweep)."""
    for dtype in (object, "str", pd.StringDtype()):
        col = pd.Series(["FSM", "RSS", "FSM"], dtype=dtype)
        assert io._csv_column(col) == ["FSM", "RSS", "FSM"]
    df = pd.DataFrame({"m": pd.Series(["a", "b"], dtype="str"), "x": [1.0, 2.0]})
    assert io.csv_text(df) == df.to_csv(index=False, lineterminator="\n")
    # missing text is written empty, as pandas does; text needing quotes is left to it
    for dtype in (object, "str", "string"):
        df = pd.DataFrame({"m": pd.Series(["a", None, "b"], dtype=dtype), "x": [1, 2, 3]})
        assert io._csv_column(df["m"]) == ["a", "", "b"]
        assert io.csv_text(df) == df.to_csv(index=False, lineterminator="\n")
    assert io._csv_column(pd.Series([np.nan, "a"], dtype=object)) == ["", "a"]
    assert io._csv_column(pd.Series(["", "a"], dtype="str")) == ["", "a"]  # impact_type
    assert io._csv_column(pd.Series(["a,b", "c"], dtype="str")) is None


def test_write_csv_atomic_writes_it(tmp_path):
    df = next(_frames())
    path = io.write_csv_atomic(df, tmp_path / "x.csv")
    assert path.read_bytes() == df.to_csv(index=False).encode()
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask()


def assert_layout_is_pandas(results, scenario, tmp_path):
    """Every reference-layout file ``write_jrc_layout`` writes is the scenario's frame as
    pandas writes it (the columns formatted once for all files, not per file)."""
    from jaxcutin import scenarios

    n = io.write_jrc_layout(results, tmp_path, scenario)
    frames = list(scenarios.get(scenario).jrc_frames(results))
    assert n == len(frames) > 0
    for rel, frame in frames:
        assert (tmp_path / rel).read_text() == frame.to_csv(index=False, lineterminator="\n"), rel
    assert len(list(tmp_path.rglob("*.csv"))) == n


def test_jrc_layout_is_pandas_for_odd_results(tmp_path):
    """A results frame with a shuffled, gapped index and text that pandas must quote."""
    rng = np.random.default_rng(5)
    n = 60
    res = pd.DataFrame({
        "model": rng.choice(["FSM", "RSS"], n), "speed_range": rng.choice(["low", "high"], n),
        "ego_kmh": rng.choice([60, 90], n), "cut_in_kmh": 10, "long_dist": rng.random(n),
        "lat_vel": rng.choice([0.1, 0.30000000000000004, 1.7], n), "crash": rng.random(n) < .5,
        "crash_type": rng.integers(0, 3, n), "min_ttc": np.where(rng.random(n) < .2, np.nan,
                                                                 rng.random(n) * 5),
        "pfs": rng.random(n), "cfs": rng.random(n)}, index=rng.permutation(3 * n)[:n])
    assert_layout_is_pandas(res, "cut_in", tmp_path / "a")
    res["min_ttc"] = res["min_ttc"].astype(object)
    res.loc[res.index[0], "min_ttc"] = "a,b"  # this column now leaves its files to pandas
    assert_layout_is_pandas(res, "cut_in", tmp_path / "b")


def test_a_subclass_that_overrides_the_frames_is_written_from_them(tmp_path, monkeypatch):
    """A plugin scenario subclassing a built-in one and overriding only ``jrc_frames``
    gets its own files, not its parent's ``jrc_parts``."""
    from pathlib import Path

    from jaxcutin import scenarios
    from jaxcutin.scenarios.cut_in import CutIn

    class Mine(CutIn):
        def jrc_frames(self, results):
            yield Path("mine.csv"), results[["model", "crash"]]

    monkeypatch.setattr(scenarios, "get", lambda name: Mine())
    res = pd.DataFrame({"model": ["FSM", "RSS"], "crash": [True, False]})
    assert io.write_jrc_layout(res, tmp_path, "mine") == 1
    assert (tmp_path / "mine.csv").read_text() == "model,crash\nFSM,True\nRSS,False\n"
