"""The inference study: it runs end to end in quick mode, its 2-D truth is exact, and its 2-D table holds
the errors measured against an independent closed form."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

import i2c_fg as i2c
from i2c_fg.cli import main
from i2c_fg.studies import inference

from conftest import QUOTED, ROUND_OFF  # noqa: E402
from reference import (
    PAPER_EXAMPLE_ERRORS,
    paper_example_belief,
    paper_example_exact,
    paper_example_function,
)

#: The study's table is written with Python's float repr: it holds the errors to round-off.
TABLE = 1e-9


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    assert main(["study", "inference", "--quick", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def moments_table(study):
    with (study / "moments_2d.csv").open() as f:
        return {r["method"]: r for r in csv.DictReader(f)}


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


@pytest.mark.parametrize("belief", ["paper", "shifted"])
def test_study_truth_is_the_exact_closed_form(belief):
    """The study's example_moments against reference.paper_example_exact (written separately)."""
    if belief == "paper":
        m, P = inference.example_belief()
        np.testing.assert_allclose(P, paper_example_belief()[1], rtol=0, atol=ROUND_OFF)
    else:
        m, P = np.array([0.3, -0.2]), np.array([[0.4, 0.1], [0.1, 0.2]])
    x = np.random.default_rng(0).standard_normal((5, 2))
    np.testing.assert_allclose(inference.example_function(x), paper_example_function(x), rtol=0, atol=ROUND_OFF)
    mean, cov = inference.example_moments(m, P)
    exact_mean, exact_cov, _ = paper_example_exact(m, P)
    np.testing.assert_allclose(mean, exact_mean, rtol=0, atol=ROUND_OFF)
    np.testing.assert_allclose(cov, exact_cov, rtol=0, atol=ROUND_OFF)


def test_2d_table_holds_the_errors_against_the_exact_moments(moments_table):
    """Gauss-Hermite(4) is 1.517e-5 (mean) and 1.482e-3 (covariance) from the truth, among the others."""
    m, P = paper_example_belief()
    exact_mean, exact_cov, _ = paper_example_exact(m, P)
    backends = {"linearize": i2c.Linearize(), "cubature": i2c.Cubature(),
                **{f"gauss_hermite({p})": i2c.GaussHermite(p) for p in (3, 4, 5)}}
    for name, backend in backends.items():
        mean, cov, _ = backend.moments(paper_example_function, m, P)
        errors = (np.linalg.norm(mean - exact_mean), np.linalg.norm(cov - exact_cov))
        table = (float(moments_table[name]["mean_error"]), float(moments_table[name]["cov_error"]))
        np.testing.assert_allclose(table, errors, rtol=TABLE, err_msg=name)
        np.testing.assert_allclose(table, PAPER_EXAMPLE_ERRORS[name], rtol=QUOTED, err_msg=name)
    # Gauss-Hermite converges geometrically: each extra node per coordinate gains well over a decade
    gh = [float(moments_table[f"gauss_hermite({p})"]["mean_error"]) for p in range(2, 7)]
    assert all(b < a / 10 for a, b in zip(gh, gh[1:])), gh


def test_gaussian_kl_against_the_closed_form_of_independent_coordinates():
    """KL(N(m0, S0) || N(m1, S1)) for diagonal covariances in a shared rotated frame, where it is the sum
    over coordinates of log(s1 / s0) + (s0^2 + (m0 - m1)^2) / (2 s1^2) - 1/2 (KL is rotation invariant)."""
    s0, s1 = np.array([0.7, 1.9]), np.array([1.3, 0.4])
    d0, d1 = np.array([0.2, -1.0]), np.array([-0.5, 0.3])
    per_coordinate = np.log(s1 / s0) + (s0**2 + (d0 - d1) ** 2) / (2 * s1**2) - 0.5
    angle = 0.6
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    kl = inference.gaussian_kl(R @ d0, R @ np.diag(s0**2) @ R.T, R @ d1, R @ np.diag(s1**2) @ R.T)
    assert kl == pytest.approx(per_coordinate.sum(), rel=ROUND_OFF)
