"""The inference study runs end to end in quick mode and its numbers have the expected shape."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from i2c_fg.cli import main
from i2c_fg.studies import inference


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    assert main(["study", "inference", "--quick", "--out", str(out)]) == 0
    return out


def test_quick_study_writes_every_figure_and_table_with_finite_numbers(study):
    names = {p.name for p in study.iterdir()}
    assert {"moments_2d.png", "propagation.png", "convergence.png", "alpha.png", "summary.md"} <= names
    for table in ("moments_2d", "propagation", "control", "alpha"):
        with (study / f"{table}.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert rows, table
        for row in rows:
            for key, value in row.items():
                if key in ("method", "state", "strategy", "failed") or (key.startswith("paper_") and value == ""):
                    continue  # labels, and the paper's figures where it has none
                assert math.isfinite(float(value)), (table, key, row)
    summary = (study / "summary.md").read_text()
    assert "## 3. i2c on the double cart-pole" in summary and "gauss_hermite(3)" in summary


def test_2d_ordering_and_monte_carlo_rate(study):
    with (study / "moments_2d.csv").open() as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    for key in ("mean_error", "cov_error"):
        gh, cub, lin = (float(rows[m][key]) for m in ("gauss_hermite(4)", "cubature", "linearize"))
        assert gh < cub < lin, key
    # Monte Carlo error ~ 1/sqrt(N): averaged over seeds, 100x the samples is ~10x more accurate
    m, P = inference.example_belief()
    truth = inference.monte_carlo_truth(inference.example_function, m, P, 10**6, seed=1)
    rms = {}
    for n in (100, 10_000):
        errs = [np.linalg.norm(inference.inference.MonteCarlo(n, seed=s).moments(inference.example_function, m, P)[1]
                               - truth[1]) for s in range(30)]
        rms[n] = np.sqrt(np.mean(np.square(errs)))
    assert 4.0 < rms[100] / rms[10_000] < 25.0, rms


def test_gaussian_kl_is_zero_for_equal_and_positive_otherwise():
    m, S = np.zeros(2), np.array([[1.0, 0.3], [0.3, 0.5]])
    assert inference.gaussian_kl(m, S, m, S) == pytest.approx(0.0, abs=1e-12)
    assert inference.gaussian_kl(m, S, m + 0.1, 2 * S) > 0.0
