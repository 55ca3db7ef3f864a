"""Tuning the DBN's sigmoid to lane-change labels (jax.grad through the LE filter)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxcutin import calibration as calibrate
from jaxcutin import cli
from jaxcutin import tuning as tune
from jaxcutin.models import dbn
from jaxcutin.models import params as model_params


@pytest.fixture(scope="module")
def samples():
    return calibrate.label_samples(lat_vels=(0.1, 0.3, 0.6, 1.0, 1.5))


def test_label_loss_gradient_equals_finite_differences(samples):
    base = dbn.DBNParams()
    x0 = np.asarray(tune._to_x(base))

    @jax.jit  # one program for the nine evaluations (eager, each traced and compiled anew)
    def loss(x):
        return tune.label_loss(tune._from_x(x, base), samples)

    g = np.asarray(jax.grad(loss)(x0))
    for i in range(4):
        h = 1e-5
        e = np.eye(4)[i] * h
        fd = (float(loss(x0 + e)) - float(loss(x0 - e))) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=1e-4)


@pytest.mark.slow
def test_fit_lowers_the_loss_and_refits_the_threshold():
    r = tune.tune(steps=40, lr=0.05)
    assert r.losses[-1] < 0.5 * r.losses[0]
    assert r.start == dbn.DBNParams()
    s = calibrate.label_samples()
    prob = np.asarray(calibrate.p_le(s, r.params))[s.keep]
    assert calibrate.balanced_accuracy(prob, s.label[s.keep], r.params.threshold) == \
        pytest.approx(r.balanced_accuracy, abs=1e-12)
    paper_prob = np.asarray(calibrate.p_le(s))[s.keep]
    assert r.balanced_accuracy > calibrate.balanced_accuracy(
        paper_prob, s.label[s.keep], dbn.DBNParams().threshold)


def test_nan_loss_stops_and_names_the_step():
    with pytest.raises(tune.TuneError, match="at step 1"):
        tune.tune(steps=5, lr=1e8)


@pytest.mark.parametrize("args, message", [
    (["--objective", "speed"], "objective must be one of"),
    (["--steps", "0"], "steps must be a whole number >= 1"),
    (["--lr", "-1"], "--lr must be a finite number > 0"),
    (["--lr", "nan"], "--lr must be"),
])
def test_tune_bad_arguments(tmp_path, capsys, args, message):
    out = tmp_path / "p.json"
    assert cli.main(["tune", "--out", str(out), *args]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_tune_cli_writes_params_sweep_reads(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["tune", "--out", str(blocker / "p.json")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    out = tmp_path / "p.json"
    assert cli.main(["tune", "--out", str(out), "--steps", "5", "--lr", "1e8"]) == 2
    assert "at step 1" in capsys.readouterr().err and not out.exists()
    assert cli.main(["tune", "--out", str(out), "--steps", "10", "--seed", "3"]) == 0
    d = json.loads(out.read_text())
    for key in ("threshold", "s_v", "m_v", "s_o", "m_o"):
        assert np.isfinite(d[key])
    assert model_params.load(dbn.MODEL, out).threshold == d["threshold"]
    text = capsys.readouterr()
    assert "step     0  loss" in text.err and "wrote" in text.out
