"""UN R157's verdict on a sweep: the ALKS must avoid every collision that the competent
and careful human driver (``CC_human_driver``, R157 Annex 4 Appendix 3) avoids.

For each model, a **failure** is a case where it crashes and CC_human_driver, in the
same case, does not. The cases where CC_human_driver crashes are the unavoidable ones
(the ASAM catalogue's 4.4_2, "cut-in unavoidable collision": there, avoiding the
collision is no pass criterion) and are counted apart. The verdict needs every case
run to its end (protocol ``full``): under ``jrc`` CC_human_driver's early stop hides
crashes.

``r157.csv``: ``model, protocol, cases, crashes, unavoidable_cases, crashes_unavoidable,
avoidable_cases, failures, pass_pct`` (``pass_pct``: the avoidable cases without a
failure, %); ``r157_failures.csv``: the failing (model, case) rows.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from . import io, scenarios

REFERENCE = "CC_human_driver"
COLUMNS = ("model", "protocol", "cases", "crashes", "unavoidable_cases", "crashes_unavoidable",
           "avoidable_cases", "failures", "pass_pct")


def case_keys(results: pd.DataFrame) -> list[str]:
    """The columns that identify a case in ``results`` (its scenario's case columns,
    the range and, with perception, the draw)."""
    scn = scenarios.get(results.attrs.get("scenario", "cut_in"))
    keys = [c for c in ("speed_range", *scn.case_columns, "draw") if c in results.columns]
    return keys


def verdict(results: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``(table, failures)`` of a sweep that includes CC_human_driver (see the module)."""
    if REFERENCE not in set(results["model"]):
        raise ValueError(f"the R157 verdict needs {REFERENCE} among the models")
    keys = case_keys(results)
    ref = results[results["model"] == REFERENCE][keys + ["crash"]]
    if ref.duplicated(keys).any():
        raise ValueError("the R157 verdict needs each case once per model")
    ref = ref.rename(columns={"crash": "reference_crash"})
    rows, failures = [], []
    for model, g in results.groupby("model", sort=False):
        m = g.merge(ref, on=keys, how="left", validate="one_to_one")
        crash = m["crash"].to_numpy(bool)
        unavoidable = m["reference_crash"].to_numpy(bool)
        fail = crash & ~unavoidable
        avoidable = int((~unavoidable).sum())
        rows.append({
            "model": model, "protocol": ",".join(sorted(set(g["protocol"]))),
            "cases": len(m), "crashes": int(crash.sum()),
            "unavoidable_cases": int(unavoidable.sum()),
            "crashes_unavoidable": int((crash & unavoidable).sum()),
            "avoidable_cases": avoidable, "failures": int(fail.sum()),
            "pass_pct": 100.0 * (avoidable - fail.sum()) / avoidable if avoidable else np.nan,
        })
        failures.append(g[fail])
    return pd.DataFrame(rows, columns=list(COLUMNS)), pd.concat(failures, ignore_index=True)


def write(results: pd.DataFrame, out: Path) -> tuple[Path, Path]:
    table, failures = verdict(results)
    return (io.write_csv_atomic(table, Path(out) / "r157.csv"),
            io.write_csv_atomic(failures, Path(out) / "r157_failures.csv"))


def after_sweep(results: pd.DataFrame, out: Path, protocol: str,
                say: Callable[[str], None]) -> None:
    """``sweep``'s r157.csv: written under protocol full with CC_human_driver among the
    models, else one line saying why not."""
    if REFERENCE not in set(results["model"]):
        return
    if protocol != "full":
        say("r157.csv: not written (the verdict needs --protocol full: under jrc "
            "CC_human_driver's early stop hides crashes)")
        return
    table, _ = verdict(results)
    paths = write(results, out)
    say(f"wrote {paths[0]} and {paths[1]}")
    say("R157 (failures: crashes CC_human_driver avoids in the same case; its own crashes "
        "are the unavoidable cases, 4.4_2):")
    say(table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
