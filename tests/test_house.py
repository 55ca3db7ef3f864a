"""The house: no import cycles; models and scenarios enter through their registries."""

from __future__ import annotations

import ast
import dataclasses
import os
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxcutin
from jaxcutin import figures, models, scenarios
from jaxcutin.models import cc_human_driver
from jaxcutin.models.base import SafetyModel

PACKAGE = Path(jaxcutin.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """``module -> the jaxcutin modules it imports`` (function-level imports included)."""
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[:len(base) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in files else mod
                           for a in node.names]
            else:
                continue
            deps |= {t for t in targets if t in files and t != name}
        graph[name] = deps
    return graph


def test_no_import_cycle():
    graph = import_graph()
    assert "jaxcutin.engine" in graph and graph["jaxcutin.figures"]
    state: dict[str, int] = {}

    def visit(node, path):
        state[node] = 1
        for dep in sorted(graph[node]):
            if dep == "jaxcutin":  # the package's facade, imported by nothing inside
                continue
            if state.get(dep) == 1:
                pytest.fail("import cycle: " + " -> ".join([*path, node, dep]))
            if dep not in state:
                visit(dep, [*path, node])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])


def test_the_graph_sees_function_level_imports():
    # reproduce draws the figures through a function-level import: the walk must see it
    assert "jaxcutin.figures" in import_graph()["jaxcutin.reproduce"]


def test_every_registered_model_declares_its_scenarios():
    for name in models.names():
        m = models.get(name)
        assert set(m.checks) <= set(scenarios.REGISTRY), name
        assert "cut_in" in m.checks


def test_lane_scenarios_need_an_initial_gap():
    assert scenarios.get("cut_out").supports(models.get("Reg157")) == (
        "Reg157 has no cut_out check (JRC-FSM compares FSM, CC_human_driver, RSS there)")
    assert scenarios.get("cut_in").supports(models.get("DBN")) is None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SlowParams(cc_human_driver.CCParams):
    critical_ttc_s: float = 2.5


SIXTH = SafetyModel("Sixth", SlowParams, cc_human_driver.init, {"cut_in": cc_human_driver.check},
                    cc_human_driver.react, stops_early=True)


def test_a_sixth_model_reaches_sweeps_and_figures(monkeypatch):
    monkeypatch.setitem(models.REGISTRY, "Sixth", SIXTH)
    assert "Sixth" in jaxcutin.api.scenario_models("cut_in", None)
    cases = jaxcutin.scenarios.get("cut_in").grid_frame("low").iloc[::97]
    res = jaxcutin.sweep(models=["CC_human_driver", "Sixth"], cases=cases)
    assert set(res["model"]) == {"CC_human_driver", "Sixth"}
    res = res.assign(speed_range="low")
    # the figures take the models and their colours from the results and the registry
    assert list(figures.crash_points_data(res, 60, 10)) == ["CC_human_driver", "Sixth"]
    colour, _ = figures.style("Sixth")
    assert colour in figures.SPARE_COLOURS and colour != figures.style("CC_human_driver")[0]
    assert np.isfinite(res["min_ttc"]).all()


def test_reproduce_tables_take_a_model_the_paper_lacks(monkeypatch):
    from jaxcutin import paper, reproduce

    monkeypatch.setitem(models.REGISTRY, "Sixth", SIXTH)
    grid = jaxcutin.api.case_frame("all")
    pairs = [(e, c) for _, e, c in paper.CRITICAL]
    keep = grid[[(e, c) in pairs for e, c in zip(grid["ego_kmh"], grid["cut_in_kmh"],
                                                 strict=True)]].iloc[::7]
    names = [*paper.MODELS, "Sixth"]
    results = {}
    for protocol in ("jrc", "full"):
        res = jaxcutin.sweep(models=names, cases=keep[list(keep.columns[1:])],
                             protocol=protocol)
        res["speed_range"] = np.tile(keep["speed_range"].to_numpy(), len(names))
        results[protocol] = res
    pct = reproduce.crash_percentage(results, paper.tables())
    six = pct[pct["model"] == "Sixth"]
    assert len(six) == 4 and six["paper_crash_pct"].isna().all() and six["crash_pct"].notna().all()
    crit = reproduce.critical_scenarios(results, paper.tables())
    six = crit[crit["model"] == "Sixth"]
    assert len(six) == 8 and six["paper_crashes"].isna().all()
    fsm = crit[crit["model"] == "FSM"]
    assert fsm.loc[fsm["protocol"] == "jrc", "paper_crashes"].notna().all()
    assert fsm.loc[fsm["protocol"] == "full", "paper_crashes"].isna().all()  # jrc numbers


def test_figures_and_crash_maps_draw_from_a_small_sweep(tmp_path):
    """The fast tier's check of the drawing code (the slow tier draws the paper's)."""
    import matplotlib.image as mpimg

    from jaxcutin import plots

    grid = jaxcutin.api.case_frame("low")
    pair = grid[(grid["ego_kmh"] == 60) & (grid["cut_in_kmh"] == 10)].iloc[::3]
    res = jaxcutin.sweep(models=["CC_human_driver", "DBN"], cases=pair.iloc[:, 1:])
    res["speed_range"] = "low"
    full = jaxcutin.sweep(models=["CC_human_driver", "DBN"], cases=pair.iloc[:, 1:],
                          protocol="full").assign(speed_range="low")
    paths = [figures.ttc_maps(res, tmp_path / "ttc.png", 60, 10),
             figures.crash_points(res, tmp_path / "crashes.png", 60, 10),
             figures.dbn_vs_cc({"jrc": res, "full": full}, tmp_path / "vs.png", 60, 10)[0],
             figures.crash_by_speed({"jrc": res, "full": full}, tmp_path / "speed.png"),
             plots.crash_maps(res, "cut_in", tmp_path / "map.png")]
    for p in paths:
        image = mpimg.imread(p)
        assert image.shape[0] > 300 and image[..., :3].std() > 0.05, p


@pytest.mark.slow
def test_two_devices_equal_one_bit_for_bit(tmp_path):
    """The case axis sharded over 2 host devices (XLA's forced device count, the user's
    XLA_FLAGS kept): both grids, all five models, both protocols, off-grid cases and a
    trace, with and without perception noise and latency, bit for bit what one device
    gives. The one-device run keeps this process's XLA_FLAGS, so its programs are the
    suite's own (read from the compilation cache where another test made them first)."""
    import pickle
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(SHARD_SCRIPT)
    out = {}
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                     if not f.startswith("--xla_force_host_platform_device_count="))
    for n in (1, 2):
        forced = f" --xla_force_host_platform_device_count={n}" if n > 1 else ""
        env = {**os.environ, "XLA_FLAGS": (flags + forced).strip()}
        r = subprocess.run([sys.executable, str(script), str(tmp_path / f"{n}.pkl")],
                           env=env, capture_output=True, text=True, check=True)
        assert r.stderr.strip().splitlines()[-1] == f"devices {n}", r.stderr
        out[n] = pickle.loads((tmp_path / f"{n}.pkl").read_bytes())
    for k, a in out[1].items():
        b = out[2][k]
        assert list(a.columns) == list(b.columns)
        for col in a.columns:
            x, y = a[col].to_numpy(), b[col].to_numpy()
            if x.dtype.kind == "f":
                assert (x.view(np.int64) == y.view(np.int64)).all(), (k, col)
            else:
                assert (x == y).all(), (k, col)


SHARD_SCRIPT = """
import pickle, sys
import jax, numpy as np, pandas as pd
import jaxcutin
res = {pr: jaxcutin.sweep(models="all", protocol=pr) for pr in ("jrc", "full")}
rng = np.random.default_rng(4)
cases = pd.DataFrame({"ego_kmh": rng.uniform(20, 140, 301), "long_dist": rng.uniform(1, 80, 301),
                      "lat_vel": rng.uniform(0, 3, 301)})
cases["cut_in_kmh"] = cases["ego_kmh"] * rng.uniform(0.1, 0.9, 301)
res["off"] = jaxcutin.sweep(models="all", cases=cases)
res["trace"] = jaxcutin.traces("DBN", cases.iloc[:3])[0]
seen = jaxcutin.Perception(0.2, 0.2, 0.3, "poisson")
res["seen"] = jaxcutin.sweep(models="all", cases=cases, perception=seen, draws=2)
res["seen_trace"] = jaxcutin.traces("DBN", cases.iloc[:3], perception=seen)[0]
pickle.dump(res, open(sys.argv[1], "wb"))
print("devices", jax.device_count(), file=sys.stderr)
"""


def test_installed_plugins_are_registered_and_a_broken_one_is_skipped(monkeypatch):
    """``models.load_plugins`` (what an installed package's entry point reaches; the pip
    install itself is in the slow tier, tests/test_plugin.py): a plugin's model is
    registered once, and one that fails to load is skipped with a warning naming it."""
    sixth = dataclasses.replace(SIXTH, name="Seventh")

    class EntryPoint:
        def __init__(self, name, value, load):
            self.name, self.value, self.load = name, value, load

    def broken():
        raise ImportError("no module named 'nowhere'")

    points = [EntryPoint("Seventh", "pkg:MODEL", lambda: sixth),
              EntryPoint("Broken", "nowhere:MODEL", broken)]
    monkeypatch.setattr(models, "entry_points", lambda group: points
                        if group == models.ENTRY_POINT_GROUP else [])
    monkeypatch.setattr(models, "_plugins_loaded", False)
    monkeypatch.setattr(models, "REGISTRY", dict(models.REGISTRY))
    with pytest.warns(UserWarning, match=r"plugin 'Broken' \(nowhere:MODEL\) not loaded"):
        assert "Seventh" in models.names()
    assert models.get("Seventh") is sixth and "Broken" not in models.names()
