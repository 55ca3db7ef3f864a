"""The command line as a user runs it: outputs, errors before compiling, atomic files."""

from __future__ import annotations

import os
import subprocess
import sys

import pandas as pd
import pytest

from jaxcutin import cli, io


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "jaxcutin", *args], capture_output=True,
                          text=True, timeout=600)


@pytest.fixture()
def cases_file(tmp_path):
    path = tmp_path / "cases.csv"
    pd.DataFrame({
        "ego_kmh": [60, 90, 47.5], "cut_in_kmh": [10, 10, 20.2],
        "long_dist": [20, 41, 12.5], "lat_vel": [1.0, 1.7, 2.4],
    }).to_csv(path, index=False)
    return path


def test_sweep_cases_file(tmp_path, cases_file):
    out = tmp_path / "out"
    r = run_cli("sweep", "--cases", str(cases_file), "--models", "FSM,Reg157", "--out", str(out))
    assert r.returncode == 0, r.stderr
    df = pd.read_csv(out / "cases_results.csv")
    assert len(df) == 6
    assert list(df.columns[:7]) == ["model", "protocol", "speed_range", "ego_kmh", "cut_in_kmh",
                                    "long_dist", "lat_vel"]
    assert {"peak_decel_mps2", "peak_jerk_mps3", "first_unsafe_s"} <= set(df.columns)
    assert "Crash % by model" in r.stdout and "compile" in r.stdout
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "temporary file left"


def test_sweep_grid_writes_reference_layout(tmp_path):
    out = tmp_path / "grid"
    r = run_cli("sweep", "--scenario", "cut_in", "--range", "low", "--models", "CC_human_driver",
                "--out", str(out))
    assert r.returncode == 0, r.stderr
    files = sorted((out / "cut_in_low_speed").glob("*.csv"))
    assert len(files) == 15
    summ = pd.read_csv(out / "summary.csv")
    assert list(summ.columns) == ["scenario", "model", "protocol", "speed_range", "ego_kmh",
                                  "cut_in_kmh", "cases", "crashes", "crash_pct", "avg_min_ttc",
                                  "ended_early", "mean_impact_kmh"]
    # the cases CC_human_driver ended early are among those averaged, and counted beside
    assert (summ["ended_early"] <= summ["cases"] - summ["crashes"]).all()
    assert summ["ended_early"].sum() > 0
    assert summ["cases"].sum() == 15_930
    assert "23.4" in r.stdout  # CC_human_driver's low-speed crash % in the paper


@pytest.mark.parametrize(
    "args, message",
    [
        (["sweep", "--models", "FSM,Foo"], "unknown model 'Foo'"),
        (["sweep", "--scenario", "merge"],
         "--scenario must be one of cut_in, cut_out, car_following, alks_cut_in; got 'merge'"),
        (["sweep", "--range", "medium"], "--range must be one of low, high, all; got 'medium'"),
        (["sweep", "--dtype", "float16"], "--dtype must be one of float64, float32"),
        (["sweep", "--protocol", "half"], "--protocol must be one of jrc, full"),
        (["sweep", "--scenario", "cut_out", "--no-measures"],
         "--no-measures: scenario cut_out folds no crash severity"),
        (["sweep", "--models", "Foo"], "--models: unknown model 'Foo'"),
        (["one-case", "--model", "Foo", "--ego-speed", "50"], "--model: unknown model 'Foo'"),
        (["tune", "--objective", "x", "--out", "p.json"], "--objective must be one of labels"),
        (["tune", "--steps", "0", "--out", "p.json"], "--steps must be a whole number >= 1"),
        (["one-case", "--model", "RSS", "--ego-speed", "-3", "--cut-in-speed", "1",
          "--lateral-speed", "1", "--front-distance", "3"], "--ego-speed (ego_kmh) must be"),
        (["one-case", "--model", "RSS", "--ego-speed", "50", "--cut-in-speed", "60",
          "--lateral-speed", "1", "--front-distance", "3"], "must be below --ego-speed"),
        (["one-case", "--model", "RSS", "--ego-speed", "50", "--cut-in-speed", "10",
          "--lateral-speed", "nan", "--front-distance", "3"], "--lateral-speed (lat_vel)"),
    ],
)
def test_bad_arguments_fail_before_compiling(tmp_path, capsys, args, message):
    if args[0] == "sweep":
        args = [*args, "--out", str(tmp_path / "o")]
    code = cli.main(args)
    err = capsys.readouterr().err
    assert code == 2
    assert message in err
    assert "compiled" not in err


def test_bad_cases_file(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("ego_kmh,cut_in_kmh,long_dist,lat_vel\n60,10,-4,1\n")
    assert cli.main(["sweep", "--cases", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert (f"long_dist must be finite and in [0, 1000] m; line 2 of {bad} has -4.0"
            in capsys.readouterr().err)  # the CSV file's own line (header: line 1)
    assert cli.main(["sweep", "--cases", str(tmp_path / "nope.csv"), "--out", str(tmp_path)]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_out_nonroot(tmp_path, capsys):  # pragma: no cover - CI runs as root
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    assert cli.main(["sweep", "--out", str(ro / "x")]) == 2


def test_unwritable_out(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert cli.main(["sweep", "--out", str(blocker)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert cli.main(["sweep", "--out", str(blocker / "sub")]) == 2
    assert "cannot be written" in capsys.readouterr().err


def test_one_case_trace(tmp_path):
    out = tmp_path / "trace.csv"
    r = run_cli("one-case", "--model", "FSM", "--ego-speed", "90", "--cut-in-speed", "10",
                "--lateral-speed", "1.7", "--front-distance", "41", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "crash:" in r.stdout and "minTTC" in r.stdout
    df = pd.read_csv(out)
    for col in ("time_s", "ego_x_m", "cut_x_m", "cut_y_m", "ego_v_mps", "decel_mps2",
                "jerk_mps3", "gap_long_m", "gap_lat_m", "ttc_s", "safe"):
        assert col in df.columns
    assert len(df) == 350 + 12 + 1  # samples of a lat_vel = 1.7 case


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    class Boom(pd.DataFrame):
        def to_csv(self, *a, **k):
            raise KeyboardInterrupt

    target = tmp_path / "x.csv"
    target.write_text("old\n")
    with pytest.raises(KeyboardInterrupt):
        io.write_csv_atomic(Boom({"a": [1]}), target)
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["x.csv"]


def test_plot_option_and_map_data(tmp_path, grid_results):
    from jaxcutin import plots

    data = plots.map_data(grid_results, "cut_in")
    summ = __import__("jaxcutin").summary(grid_results).set_index(
        ["model", "speed_range", "ego_kmh", "cut_in_kmh"])
    m = data[("FSM", "high")]
    assert m.loc[10, 90] == pytest.approx(summ.loc[("FSM", "high", 90, 10), "crash_pct"])
    assert m.loc[10, 90] == pytest.approx(170 / 1080 * 100)  # the paper's 90/10 FSM row
    path = plots.crash_maps(grid_results, "cut_in", tmp_path / "map.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = tmp_path / "o"
    assert cli.main(["sweep", "--scenario", "car_following", "--models", "RSS", "--out",
                     str(out), "--plot"]) == 0
    assert (out / "car_following_crash_map.png").stat().st_size > 10_000


def test_sweep_without_the_measures_keeps_every_other_column(tmp_path, cases_file, capsys):
    """``--no-measures``: the crash-only scenario; the measures' columns are left out, every
    other column is the full sweep's bit for bit; a scenario without measures refuses it
    (the flag named, before anything compiles: test_bad_arguments_fail_before_compiling)."""
    import jaxcutin

    for name, extra in (("full", []), ("lean", ["--no-measures"])):
        assert cli.main(["sweep", "--cases", str(cases_file), "--models", "CC_human_driver",
                         "--out", str(tmp_path / name), *extra]) == 0
    assert "without the measures" in capsys.readouterr().err
    full, lean = (pd.read_csv(tmp_path / d / "cases_results.csv") for d in ("full", "lean"))
    measures = set(jaxcutin.scenarios.get("cut_in").measure_columns)
    assert set(full.columns) - set(lean.columns) == measures
    assert list(lean.columns) == [c for c in full.columns if c not in measures]
    pd.testing.assert_frame_equal(full[list(lean.columns)], lean)
    assert full["crash"].any() and full["impact_speed_kmh"].notna().any()


def test_params_flag_sets_any_model(tmp_path, cases_file, capsys):
    import json

    import jaxcutin
    from jaxcutin.models import rss

    p = tmp_path / "rss.json"
    p.write_text(json.dumps({"reaction_time_s": 1.5, "mu_m": 0.5}))
    out = tmp_path / "out"
    assert cli.main(["sweep", "--cases", str(cases_file), "--models", "RSS,FSM",
                     "--params", f"RSS={p}", "--out", str(out)]) == 0
    got = pd.read_csv(out / "cases_results.csv")
    want = jaxcutin.sweep(models=["RSS", "FSM"], cases=pd.read_csv(cases_file),
                          params={"RSS": rss.RSSParams(reaction_time_s=1.5, mu_m=0.5)})
    assert (got["crash"].to_numpy() == want["crash"].to_numpy()).all()
    assert (got["min_ttc"].to_numpy() == want["min_ttc"].to_numpy()).all()
    default = jaxcutin.sweep(models=["RSS"], cases=pd.read_csv(cases_file))
    assert not (got.loc[got["model"] == "RSS", "min_ttc"].to_numpy()
                == default["min_ttc"].to_numpy()).all()  # the file changed something


@pytest.mark.parametrize("arg, content, message", [
    ("RSSS={}", {}, "unknown model 'RSSS'"),
    ("RSS={}", {"reaction_tme_s": 1.0}, "--params RSS ({}): file has unknown keys reaction_tme_s"),
    ("RSS={}", {"mu_m": -1}, "--params RSS ({}): mu_m must be finite and in [0, 10], got -1"),
    ("FSM={}", {"br_min_mps2": "4"}, "br_min_mps2 must be a number, got str"),
    ("Reg157={}", {"reaction_time_s": 0.5}, "--params Reg157=...: Reg157 is not among the models"),
    ("RSS", {}, "--params takes MODEL=FILE.json"),
])
def test_params_flag_errors_name_model_and_field(tmp_path, capsys, arg, content, message):
    import json

    p = tmp_path / "p.json"
    p.write_text(json.dumps(content))
    out = tmp_path / "out"
    code = cli.main(["sweep", "--models", "RSS,FSM", "--params", arg.format(p), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and message.format(p) in err[0], err
    assert not out.exists()  # refused before anything was written or compiled


@pytest.mark.slow
def test_compilation_cache_folder_and_switch(tmp_path, cases_file):
    env = {**os.environ, "JAXCUTIN_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("JAXCUTIN_NO_CACHE", None)
    r = subprocess.run([sys.executable, "-m", "jaxcutin", "--version"], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and f"compilation cache: {tmp_path / 'cache'}" in r.stdout

    def sweep(out, *extra, **more_env):
        return subprocess.run([sys.executable, "-m", "jaxcutin", "sweep", *extra, "--cases",
                               str(cases_file), "--models", "RSS", "--out", str(tmp_path / out)],
                              env={**env, **more_env}, capture_output=True, text=True,
                              timeout=600)

    assert sweep("off", "--no-cache").returncode == 0
    assert not (tmp_path / "cache").exists()  # --no-cache writes nothing
    assert sweep("off2", JAXCUTIN_NO_CACHE="1").returncode == 0
    assert not (tmp_path / "cache").exists()
    assert sweep("on").returncode == 0
    assert any((tmp_path / "cache").iterdir())  # the compiled program was kept
    warm = sweep("on2")  # the second run reads it: same outputs
    assert warm.returncode == 0
    a, b = (pd.read_csv(tmp_path / d / "cases_results.csv") for d in ("on", "on2"))
    pd.testing.assert_frame_equal(a, b)


def test_written_files_get_the_umask_permissions(tmp_path, cases_file):
    old = os.umask(0o022)
    try:
        out = tmp_path / "out"
        assert cli.main(["sweep", "--cases", str(cases_file), "--models", "RSS",
                         "--out", str(out)]) == 0
        path = io.write_csv_atomic(pd.DataFrame({"a": [1]}), tmp_path / "x.csv")
        for p in (out / "cases_results.csv", path):
            assert (p.stat().st_mode & 0o777) == 0o644, oct(p.stat().st_mode)
        os.umask(0o077)
        path = io.write_csv_atomic(pd.DataFrame({"a": [1]}), tmp_path / "y.csv")
        assert (path.stat().st_mode & 0o777) == 0o600
    finally:
        os.umask(old)


def test_one_case_out_into_a_missing_folder_is_an_error(tmp_path, capsys):
    target = tmp_path / "nope" / "t.csv"
    assert cli.main(["one-case", "--model", "RSS", "--ego-speed", "50", "--cut-in-speed", "10",
                     "--lateral-speed", "1", "--front-distance", "20", "--out",
                     str(target)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "nope").exists()


@pytest.mark.slow
def test_the_first_line_says_how_many_devices(tmp_path, cases_file):
    """A batched command's first line names the devices its cases are split over: two
    forced host devices say 2 (jaxcutin adds its own XLA flags to the user's)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    r = subprocess.run([sys.executable, "-m", "jaxcutin", "sweep", "--cases", str(cases_file),
                        "--models", "RSS", "--out", str(tmp_path / "o")], capture_output=True,
                       text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr
    first = r.stderr.splitlines()[0]
    assert first.startswith("jaxcutin sweep:") and first.endswith("on 2 CPU devices"), first
    one = subprocess.run([sys.executable, "-m", "jaxcutin", "boundary", "--pair", "60/10",
                          "--lat-vel", "1.0", "--gap", "1:20", "--models", "RSS", "--out",
                          str(tmp_path / "b")], capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr
    first = one.stderr.splitlines()[0]  # one device: CPU here, a GPU where there is one
    assert first.startswith("jaxcutin boundary:") and " on 1 " in first and \
        first.endswith(" device"), first


def test_top_level_help_lists_every_command(capsys):
    """``jaxcutin --help`` formats every command's help (a bare % once broke it)."""
    from jaxcutin import cli

    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for cmd in ("sweep", "reproduce", "montecarlo", "rare", "falsify", "robustness"):
        assert cmd in text


def test_the_command_line_imports_its_commands_libraries_lazily():
    """``import jaxcutin.cli`` (every ``jaxcutin`` start, ``--help`` too) loads the command
    modules, not the libraries they run (montecarlo, rare, falsify, robustness, ...)."""
    code = ("import sys, jaxcutin.cli; print(' '.join(m for m in ('montecarlo', 'rare', "
            "'falsify', 'robustness', 'reproduce', 'openscenario', 'export', 'scipy', 'tqdm', "
            "'matplotlib') if f'jaxcutin.{m}' in sys.modules or m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [], r.stdout
