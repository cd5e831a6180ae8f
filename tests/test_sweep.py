"""The sweep runner: a Dask LocalCluster gives the serial in-process table bit for bit, a killed run
resumes to the same table, a failing cell is a row and the others complete, bad input is refused.

The serial path (scheduler="serial") is the reference: it runs each cell in this process, one
after the other. Tables are compared as the CSV text of every column except the wall times
(``time_*``), read with the csv module rather than the runner's own Table.
"""

from __future__ import annotations

import csv
import json

import pytest

from i2c_fg import sweep
from i2c_fg.sweeps import names, paper

#: Workers of every cluster run (the machine's two cores).
WORKERS = 2


def reproducible_csv(path) -> list[list[str]]:
    """results.csv as text cells, without the wall-time columns."""
    with open(path, newline="") as handle:
        header, *rows = list(csv.reader(handle))
    keep = [i for i, name in enumerate(header) if not name.startswith("time_")]
    return [[line[i] for i in keep] for line in [header, *rows]]


@pytest.fixture(scope="module")
def quick_cells():
    return paper.table_sweep(quick=True).cells


@pytest.fixture(scope="module")
def serial(quick_cells, tmp_path_factory):
    """The reference: the quick paper-table, run serially in this process."""
    out = tmp_path_factory.mktemp("serial")
    table = sweep.run(quick_cells, out, scheduler="serial", progress=False, summary=paper.table_summary)
    return out, table


def test_quick_sweep_is_complete_and_sorted(serial, quick_cells):
    out, table = serial
    ids = [row["id"] for row in table.rows]
    assert ids == sorted(cell.id for cell in quick_cells) and len(ids) == 12
    assert all(row["status"] == "ok" for row in table.rows)
    for row in table.rows:
        assert row["p10"] <= row["p50"] <= row["p90"]
        assert row["rollouts"] == paper.QUICK_ROLLOUTS
    assert (out / "summary.md").read_text().startswith("# paper-table")


def test_local_cluster_gives_the_serial_table_bit_for_bit(serial, quick_cells, tmp_path):
    table = sweep.run(quick_cells, tmp_path, workers=WORKERS, progress=False)
    assert reproducible_csv(tmp_path / "results.csv") == reproducible_csv(serial[0] / "results.csv")
    assert table.without_timing() == serial[1].without_timing()


def test_killed_sweep_resumes_to_the_same_table(serial, quick_cells, tmp_path):
    kill_after = 5

    def kill(done, total, row):
        if done == kill_after:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep.run(quick_cells, tmp_path, workers=WORKERS, progress=kill)
    with open(tmp_path / "results.csv", newline="") as handle:
        assert len(list(csv.DictReader(handle))) == kill_after  # every completed row was flushed
    assert not (tmp_path / "summary.md").exists()

    calls = []
    sweep.run(quick_cells, tmp_path, workers=WORKERS, progress=lambda done, total, row: calls.append(row["id"]))
    assert len(calls) == len(quick_cells) - kill_after  # only the missing cells ran
    assert reproducible_csv(tmp_path / "results.csv") == reproducible_csv(serial[0] / "results.csv")


def test_a_row_cut_short_is_recomputed(serial, quick_cells, tmp_path):
    lines = (serial[0] / "results.csv").read_text().splitlines()
    (tmp_path / "results.csv").write_text("\n".join(lines[:4]) + "\n" + lines[4][:30])  # a kill mid-write
    calls = []
    sweep.run(quick_cells, tmp_path, scheduler="serial", progress=lambda d, t, row: calls.append(row["id"]))
    assert len(calls) == len(quick_cells) - 3
    assert reproducible_csv(tmp_path / "results.csv") == reproducible_csv(serial[0] / "results.csv")


def test_failing_cell_is_recorded_and_the_others_complete(serial, quick_cells, tmp_path):
    """On an existing scheduler (by address): a cell that raises, one whose function does not exist."""
    from distributed import LocalCluster

    good = quick_cells[:2]
    bad = sweep.Cell("zz/bad-task", "i2c_fg.sweeps.paper:i2c_cell",
                     {**good[0].kwargs, "task": "no_such_task"})
    missing = sweep.Cell("zz/missing", "i2c_fg.sweeps.paper:no_such_function", {})
    with LocalCluster(n_workers=WORKERS, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        table = sweep.run([bad, *good, missing], tmp_path, scheduler=cluster.scheduler_address, progress=False)
    assert [row["status"] for row in table.rows] == ["ok", "ok", "error", "error"]
    assert "unknown task 'no_such_task'" in table.row("zz/bad-task")["error"]
    assert "no_such_function" in table.row("zz/missing")["error"]
    reference = serial[1].without_timing()
    for cell in good:
        ours = table.without_timing().row(cell.id)
        assert {k: v for k, v in ours.items() if v is not None} == reference.row(cell.id)
    assert "zz/bad-task" in (tmp_path / "summary.md").read_text()

    # a resume keeps the failures unless asked to retry them: then only they run (and fail again)
    calls = []
    again = sweep.run([bad, *good, missing], tmp_path, scheduler="serial", retry_errors=True,
                      progress=lambda done, total, row: calls.append(row["id"]))
    assert sorted(calls) == ["zz/bad-task", "zz/missing"]
    assert again.without_timing() == table.without_timing()


def test_paper_time_quick_counts_the_backends_points(tmp_path, capsys):
    assert sweep.main(["paper-time", "--quick", "--workers", "0", "--no-progress", "--out", str(tmp_path)]) == 0
    table = sweep.Table.read_csv(tmp_path / "results.csv")
    d = 6 + 1  # double cart-pole [x; u]
    # linearisation: the mean and +-h per coordinate; cubature: 2d points; Gauss-Hermite(4): 4^d
    assert table.row("floor/linearize")["points"] == 2 * d + 1
    assert table.row("floor/cubature")["points"] == 2 * d
    assert table.row("floor/gauss_hermite4")["points"] == 4**d
    for backend in ("linearize", "cubature", "gauss_hermite4"):
        assert table.row(f"i2c/{backend}")["iterations"] == 2
        assert table.row(f"i2c/{backend}")["time_per_iteration"] > table.row(f"floor/{backend}")["time_floor"]
    assert "| i2c cubature | 14 |" in (tmp_path / "summary.md").read_text()


def test_unknown_sweep_exits_2_with_one_line(tmp_path, capsys):
    out = tmp_path / "out"
    assert sweep.main(["no-such-sweep", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no-such-sweep" in err and all(name in err for name in names())
    assert not out.exists()


def test_bad_input_is_refused_before_any_work(quick_cells, tmp_path):
    with pytest.raises(ValueError, match="module:function"):
        sweep.Cell("a", "not a function name")
    with pytest.raises(ValueError, match="JSON"):
        sweep.Cell("a", "i2c_fg.sweeps.paper:i2c_cell", {"seed": object()})
    with pytest.raises(ValueError, match="unique"):
        sweep.run([quick_cells[0], quick_cells[0]], tmp_path, scheduler="serial")
    with pytest.raises(ValueError, match="workers"):
        sweep.run(quick_cells, tmp_path, workers=-1)
    # a results.csv computed with other arguments is not resumed
    sweep.run(quick_cells[:1], tmp_path, scheduler="serial", progress=False)
    changed = sweep.Cell(quick_cells[0].id, quick_cells[0].function, {**quick_cells[0].kwargs, "seed": 1})
    with pytest.raises(ValueError, match="other arguments"):
        sweep.run([changed], tmp_path, scheduler="serial")
    assert json.loads(json.dumps(changed.kwargs)) == changed.kwargs


def test_baseline_cell_on_the_linear_task_is_exact_lqr():
    """A baseline cell's row on the linear task: one undamped iLQR iteration is plain LQR (test_baselines), so
    its nominal cost and rollout percentiles are those of the exact LQR controller, computed here."""
    import numpy as np

    import i2c_fg as i2c

    row = paper.baseline_cell("linear", "ilqr", seed=0, rollouts=20, options={"iterations": 1, "lambda_init": 0.0})
    task = i2c.tasks.make("linear")
    lqr = i2c.task_lqr(task)
    x, u = lqr.rollout(task.x0.mean)
    # 1e-9: the LQR_TOL of test_baselines.py, the Newton step's round-off against the Riccati solution
    assert row["nominal_cost"] == pytest.approx(task.trajectory_cost(x, u).sum(), rel=1e-9)
    assert row["planned_cost"] == pytest.approx(row["nominal_cost"], rel=1e-12)
    policy = i2c.LinearGaussianPolicy(lqr.K, lqr.k, np.broadcast_to(np.eye(task.dim_u), (task.horizon,) + (
        task.dim_u, task.dim_u)).copy())
    reference = i2c.evaluate(task, policy, rollouts=20, seed=0).percentiles
    np.testing.assert_allclose([row["p10"], row["p50"], row["p90"]], list(reference.values()), rtol=1e-9)
    assert row["iterations"] == 1
    assert 0.0 < row["time_per_iteration"] == row["time_mean_iteration"] <= row["time_fit"]
