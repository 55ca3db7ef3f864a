"""The paper, once: its models, numbers and cases.

K. K. Talluri, A. L. Madsen, G. Weidl, "Enhancing Safety Standards in Automated
Systems Using Dynamic Bayesian Networks" (the DBN for cut-in scenarios).

Everything jaxcutin compares with the paper comes from here: its tables (package
data ``data/paper_tables.csv``, a copy of the shared CSV), the columns that CSV does
not hold, the scenarios its figures show, and its calibration scenario. Nothing here
computes a number of ours.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import pandas as pd

# the paper's five models, in its tables' order
MODELS = ("FSM", "RSS", "CC_human_driver", "Reg157", "DBN")

# Table "Model Performance Statistics Across Some of the Critical Scenarios": its four
# (speed range, ego km/h, cut-in km/h) pairs
CRITICAL = (("high", 90, 10), ("high", 130, 10), ("low", 30, 10), ("low", 60, 10))

# The printed "TTC Improvement by DBN (s)" column (not in paper_tables.csv; it differs
# from the difference of the printed average TTCs by up to 0.01 s)
TTC_IMPROVEMENT = {
    ("FSM", 90): -0.01, ("CC_human_driver", 90): 0.58, ("RSS", 90): -0.26, ("Reg157", 90): 0.53,
    ("FSM", 130): -0.09, ("CC_human_driver", 130): -0.07, ("RSS", 130): -0.20,
    ("Reg157", 130): -0.22,
    ("FSM", 30): 1.00, ("CC_human_driver", 30): 2.68, ("RSS", 30): 1.26, ("Reg157", 30): 2.58,
    ("FSM", 60): -0.05, ("CC_human_driver", 60): 0.31, ("RSS", 60): -0.04, ("Reg157", 60): 0.51,
}

# The one printed baseline cell that JRC-FSM's own outputs do not give: FSM's average
# TTC at 60/10 is 2.1063 s from the reference's low-grid outputs (2.11 printed to two
# decimals); the paper prints 2.10. (model, ego, cut-in, column) -> the reference's digits
DIFFERS_FROM_REFERENCE = {("FSM", 60, 10, "avg_ttc_s"): "2.11"}

# Table "Comparison of Crash Avoidance Rate and Average Minimum TTC at different Ego
# Speeds" (not in paper_tables.csv): ego km/h -> (CC %, DBN %, CC s, DBN s)
AVOIDANCE = {70: (80.0, 95.4, 3.00, 1.00), 90: (79.5, 94.5, 2.80, 0.87),
             110: (78.0, 96.7, 2.00, 0.96), 130: (77.0, 96.0, 1.10, 0.58)}
AVOIDANCE_EGO_KMH = tuple(AVOIDANCE)

# the cases and speed pairs its figures show
PROFILE_CASE = {"ego_kmh": 90.0, "cut_in_kmh": 10.0, "long_dist": 41.0, "lat_vel": 1.7}
TTC_MAP_PAIR = (110, 10)
ALL_CRASHES_PAIR = (90, 10)
DBN_VS_CC_PAIR = (70, 10)

# its calibration scenario for the LE sigmoid (outside both evaluation grids)
CALIBRATION_EGO_KMH, CALIBRATION_CUT_IN_KMH = 100.0, 60.0
CALIBRATION_LAT_VELS = tuple(round(0.05 * i, 2) for i in range(1, 41))  # 0.05 .. 2.0 m/s


@lru_cache(maxsize=1)
def _tables() -> pd.DataFrame:
    return pd.read_csv(Path(__file__).parent / "data" / "paper_tables.csv")


def tables() -> pd.DataFrame:
    """The paper's tables "Crash Percentage by Models" and the critical scenarios, one row
    per printed cell group (columns ``table, model, speed_range, ego_kmh, cut_in_kmh,
    crash_pct, crashes, avg_ttc_s``)."""
    return _tables().copy()


def crash_pct(model: str, speed_range: str) -> float:
    """The paper's crash % of ``model`` on a grid ('low' or 'high')."""
    t = _tables()
    row = t[(t["table"] == "crash_percentage") & (t["model"] == model)
            & (t["speed_range"] == speed_range)]
    return float(row["crash_pct"].iloc[0])
