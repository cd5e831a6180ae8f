"""Every notebook runs end to end in fast mode, its claims hold for the numbers it computed, and it is
committed without outputs.

After a notebook has run, one extra cell (added to the in-memory copy only) prints the numbers its text
makes claims about as JSON; each test checks them against a reference computed here, outside the notebook.
"""

from __future__ import annotations

import json
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

import i2c_fg as i2c
from i2c_fg.mpc import MPC
from i2c_fg.tasks import quadcopter

from conftest import QUOTED, ROUND_OFF  # noqa: E402
from reference import PAPER_EXAMPLE_ERRORS, paper_example_belief, paper_example_exact

DIRECTORY = Path(__file__).resolve().parents[1] / "notebooks"
MARK = "__notebook_numbers__"

#: The expressions each notebook's probe cell evaluates in the notebook's namespace.
PROBES = {
    "01_control_as_inference": {
        "K": "policy.K.tolist()",
        "rts_vs_gtsam": "float(max(np.abs(post.mean - post_gtsam.mean).max(), "
                        "np.abs(post.cov - post_gtsam.cov).max()))",
        "precision_vs_value": "float(rel)",
        "sigmas": "sigmas.tolist()",
        "gaps": "{k: list(map(float, v)) for k, v in gaps.items()}",
        "alphas": "alphas.tolist()",
        "spread": "list(map(float, spread))",
        "em_gaps": "list(map(float, record))",
        "closed_alpha": "float(closed.alpha)",
        "closed_cost": "float(closed.posterior.total_cost)",
    },
    "02_swing_up": {
        "cartpole_final_cos": "float(np.cos(post.terminal.mean[1]))",
        "cartpole_plant_success": "bool(cartpole.success(rollout.states[0, -1]))",
        "double_final_cos": "np.cos(post2.terminal.mean[1:3]).tolist()",
        "double_plant_success": "[bool(double.success(s[-1])) for s in rollouts.states]",
        "frames": "len(frames)",
        "alpha_costs": "{k: list(map(float, v)) for k, v in curves.items()}",  # the last cell's curves
    },
    "03_inference_study": {
        "truth_mean": "extra['truth'][0].tolist()",
        "truth_cov": "extra['truth'][1].tolist()",
        "moments_2d": "{r['method']: [r['mean_error'], r['cov_error'], r['kl']] for r in study.moments_2d(QUICK)[0]}",
    },
    "04_covariance_control": {
        "linear_kl": "float(linear_kl)",
        "linear_history_kl": "result.history.terminal_kl.tolist()",
        "energy": "[energy.mean.sum(), energy.feedback.sum(), energy.injected.sum()]",
        "pendulum_iterations": "int(presult.history.iterations)",
        "pendulum_kl": "presult.history.terminal_kl.tolist()",
        "rollout_kl": "float(rollout_kl)",
        "rollout_mean": "fit.mean.tolist()",
        "mean_action_kl": "float(mean_action_kl)",
    },
    "06_mpc": {
        "low_costs": "list(map(float, low_costs))",
        "low_success": "low_success",
        "low_error": "low_error",
        "velocity_std": "velocity_std",
        "high_cost": "float(high_episode.cost)",
        "ilqr_cost": "float(ilqr_episode.cost)",
    },
    "05_baselines": {
        "costs": "costs",
        "actions": "{name: s['actions'].tolist() for name, s in solutions.items()}",
        "K": "{name: s['policy'].K.tolist() for name, s in solutions.items()}",
        "k": "{name: s['policy'].k.tolist() for name, s in solutions.items()}",
        "percentiles": "percentiles",
        "upright": "upright",
        "first_costs": "{name: float(s['history'][0]) for name, s in solutions.items()}",
        "cem_options": "options['cem']",
    },
}


def test_every_notebook_has_a_probe():
    """A new notebook fails here until its claims are checked below."""
    assert sorted(p.stem for p in DIRECTORY.glob("*.ipynb")) == sorted(PROBES)


def run_notebook(stem: str, monkeypatch) -> dict:
    monkeypatch.setenv("I2C_FG_FAST", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    path = DIRECTORY / f"{stem}.ipynb"
    nb = nbformat.read(path, as_version=4)
    body = ", ".join(f"{name!r}: {expression}" for name, expression in PROBES[stem].items())
    nb.cells.append(nbformat.v4.new_code_cell(f"import json as _json\nprint({MARK!r} + _json.dumps({{{body}}}))"))
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(DIRECTORY)}}).execute()
    text = "".join(o.get("text", "") for o in nb.cells[-1].outputs if o.output_type == "stream")
    return json.loads(text.split(MARK, 1)[1])


def test_control_as_inference(monkeypatch):
    numbers = run_notebook("01_control_as_inference", monkeypatch)
    task = i2c.tasks.make("linear")
    prior = i2c.LinearGaussianPolicy.open_loop(np.zeros(1), 100.0 * np.eye(1), task.horizon, task.dim_x)
    lqr_reg, lqr = i2c.task_lqr(task, control_prior=prior, alpha=300.0), i2c.task_lqr(task)
    # section 2: GTSAM's elimination gives RTS's posterior (measured 4e-11), and the gains are
    # regularised LQR's computed here (GAIN_TOL of test_lqr.py), not plain LQR's
    assert numbers["rts_vs_gtsam"] < 1e-9
    np.testing.assert_allclose(numbers["K"], lqr_reg.K, rtol=0, atol=1e-8)
    assert np.abs(np.array(numbers["K"]) - lqr.K).max() > 5e-5  # measured 8.6e-5 = the 1 / (alpha Sigma_u) gap
    # section 3: the smoothed precision minus the forward one is alpha P_t (measured 6e-10: inverting
    # covariances costs digits, as in test_lqr.py)
    assert numbers["precision_vs_value"] < 1e-8
    # section 4: the gap to plain LQR falls like 1 / Sigma_u for broad priors (a decade per decade)
    for name, gap in numbers["gaps"].items():
        slope = np.diff(np.log10(gap[-3:])) / np.diff(np.log10(numbers["sigmas"][-3:]))
        np.testing.assert_allclose(slope, -1.0, atol=0.1, err_msg=name)
    # and the posterior action's spread like alpha^-1/2 once the prior is broad
    slope = np.diff(np.log10(numbers["spread"][-3:])) / np.diff(np.log10(numbers["alphas"][-3:]))
    np.testing.assert_allclose(slope, -0.5, atol=0.05)
    # section 5: feedback EM's gap to plain LQR falls like 1 / iteration (measured 1.00002 after 10)
    em = np.array(numbers["em_gaps"])
    np.testing.assert_allclose(em[-1] * len(em) / em[0], 1.0, atol=1e-3)
    # the closed-form alpha is the number of cost dimensions (60 x 3 + 2) over the expected cost,
    # about 0.0065 as the text says (measured 0.006454)
    assert numbers["closed_alpha"] * numbers["closed_cost"] == pytest.approx(182.0, rel=1e-9)
    assert numbers["closed_alpha"] == pytest.approx(0.0065, abs=1e-4)


def test_swing_up(monkeypatch):
    numbers = run_notebook("02_swing_up", monkeypatch)
    # fast mode still swings the cart-pole up, in the plan (measured cos 0.9987) and on PyBullet
    assert numbers["cartpole_final_cos"] > 0.99 and numbers["cartpole_plant_success"]
    # the double cart-pole's plan ends upright after 40 iterations (measured 0.9906, 0.9912); its noisy
    # rollouts in fast mode are not all upright (measured 1 of 3), so they are not asserted
    assert min(numbers["double_final_cos"]) > 0.98
    assert numbers["frames"] == i2c.tasks.make("double_cartpole").horizon // 50 + 1
    # every alpha strategy lowers the expected cost (measured by 43 % to 59 % in 15 iterations)
    for name, costs in numbers["alpha_costs"].items():
        assert costs[-1] < 0.7 * costs[0], name


def test_the_swing_up_intro_names_every_phase_the_tasks_run_by_default():
    intro = nbformat.read(DIRECTORY / "02_swing_up.ipynb", as_version=4).cells[0].source
    for name in ("cartpole", "double_cartpole"):
        settings = i2c.tasks.make(name).settings
        for phase, iterations in (("refine", settings.refine), ("polish", settings.polish)):
            assert not iterations or phase in intro, (name, phase)


def test_inference_study(monkeypatch):
    numbers = run_notebook("03_inference_study", monkeypatch)
    m, P = paper_example_belief()
    exact_mean, exact_cov, _ = paper_example_exact(m, P)
    np.testing.assert_allclose(numbers["truth_mean"], exact_mean, rtol=0, atol=ROUND_OFF)
    np.testing.assert_allclose(numbers["truth_cov"], exact_cov, rtol=0, atol=ROUND_OFF)
    for name, figures in PAPER_EXAMPLE_ERRORS.items():
        np.testing.assert_allclose(numbers["moments_2d"][name][:2], figures, rtol=QUOTED, err_msg=name)
    # "linearisation misses the bend entirely (KL ~ 47)": KL(truth || fit), measured 47.53
    assert numbers["moments_2d"]["linearize"][2] == pytest.approx(47.53, rel=QUOTED)


def test_mpc(monkeypatch):
    numbers = run_notebook("06_mpc", monkeypatch)
    # the notebook's episodes are the library's, recomputed here from the same seeds (deterministic)
    low = quadcopter.make(noise="low")
    episode = MPC(low, controller="feedback").run(0)
    assert numbers["low_costs"][0] == pytest.approx(episode.cost, rel=1e-9)
    assert all(numbers["low_success"])
    # "the filter knows the state to a few millimetres" (measured 2.6e-3)
    assert numbers["low_error"] < 5e-3
    # the high-noise belief of the velocities is wider (measured 20x: 0.014 against 0.0007 m/s)
    assert numbers["velocity_std"]["high"] > 3 * numbers["velocity_std"]["low"]
    assert numbers["high_cost"] > 0.99 * numbers["low_costs"][0]  # measured 24.54 against 24.49


@pytest.mark.parametrize("path", sorted(DIRECTORY.glob("*.ipynb")), ids=lambda p: p.stem)
def test_notebook_is_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, f"{path.name} has outputs"


def test_covariance_control(monkeypatch):
    numbers = run_notebook("04_covariance_control", monkeypatch)
    # the linear task's KL by exact propagation, recomputed here from a fit of the same task
    from i2c_fg.covariance import closed_loop, kl_gaussian

    task = i2c.tasks.make("linear_covariance")
    result = i2c.I2C(task).fit()
    kl = kl_gaussian(closed_loop(task, result.policy).terminal, task.terminal_distribution)
    assert numbers["linear_kl"] == pytest.approx(kl, rel=1e-6, abs=1e-14)
    # "from about 0.6 after one iteration to round-off (~1e-14) after 15" (computed independently: 0.59, 8e-15)
    history = numbers["linear_history_kl"]
    assert len(history) == 15 and history[0] == pytest.approx(0.59, abs=0.01) and history[-1] < 1e-13
    # the pendulum in fast mode: 100 iterations, the goal KL <= 0.05 on 2,000 rollouts (measured 6.0e-3),
    # the mean inside one target std (0.032), the mean action far off (text: orders of magnitude)
    assert numbers["pendulum_iterations"] == 100
    assert numbers["rollout_kl"] <= 0.05
    assert np.all(np.abs(numbers["rollout_mean"]) < np.sqrt(1e-3))
    assert numbers["mean_action_kl"] > 100 * numbers["rollout_kl"]
    # "~5e-5 at 100 iterations" (measured 5.3e-5)
    assert numbers["pendulum_kl"][-1] == pytest.approx(5e-5, rel=0.2)


#: The best known pendulum cost (CasADi + IPOPT multiple shooting; tests/test_baselines.py).
PENDULUM_BEST = 12586.49


def test_baselines(monkeypatch):
    numbers = run_notebook("05_baselines", monkeypatch)
    task = i2c.tasks.make("pendulum")
    for name, cost in numbers["costs"].items():
        # one cost accounting: the plan's actions replayed open loop through task.transition here give the
        # notebook's cost (the rollout is deterministic, so to round-off)
        u = np.array(numbers["actions"][name])
        x = np.empty((task.horizon + 1, task.dim_x))
        x[0] = task.x0.mean
        for t in range(task.horizon):
            x[t + 1] = task.transition(x[t][None], u[t][None], t)[0]
        assert cost == pytest.approx(float(task.trajectory_cost(x, u).sum()), rel=1e-12), name
        # the percentiles are those of 100 seed-0 rollouts of the controller (K, k) on the model
        policy = i2c.LinearGaussianPolicy(np.array(numbers["K"][name]), np.array(numbers["k"][name]),
                                          np.broadcast_to(np.eye(task.dim_u), (task.horizon, 1, 1)).copy())
        reference = i2c.evaluate(task, policy, rollouts=100, seed=0)
        np.testing.assert_allclose(numbers["percentiles"][name], list(reference.percentiles.values()), rtol=1e-12,
                                   err_msg=name)
        upright = np.mean([task.success(x) for x in reference.states[:, -1]])
        assert numbers["upright"][name] == pytest.approx(upright, abs=1e-12), name
    costs = numbers["costs"]
    # "SQP reaches the best known cost, and so do box-DDP iLQR and i2c (within 0.01 %)": measured
    # 12,586.488 (SQP, iLQR) and 12,586.54 (i2c in fast mode)
    assert costs["sqp"] == pytest.approx(PENDULUM_BEST, rel=1e-4)
    assert costs["ilqr"] == pytest.approx(PENDULUM_BEST, rel=1e-4)
    assert costs["i2c"] == pytest.approx(PENDULUM_BEST, rel=1e-4)
    # "ME-iLQG and CEM stay well above the optimum (about 1.5x), far below the initial 40,000": measured
    # 1.63x (fast: 50 iterations) and 1.46x; first iterates 40,400 and 40,035
    for name in ("me_ilqg", "cem"):
        assert 1.3 * PENDULUM_BEST < costs[name] < 1.8 * PENDULUM_BEST, name
        assert costs[name] < 0.6 * numbers["first_costs"][name] and numbers["first_costs"][name] > 35e3, name
    # CEM is reproducible: the same seed and options give the same action sequence, bit for bit
    again = i2c.baselines.cem(task, seed=0, **numbers["cem_options"])
    np.testing.assert_array_equal(again.actions, numbers["actions"]["cem"])
    # the rollouts: "only about 60 to 75 % of the optimal controllers' rollouts end upright; the rest pay about
    # 5.7x" (measured upright 0.58 / 0.75 / 0.58, 90th percentiles 71,615 / 71,712 / 71,615); "ME-iLQG and CEM
    # do not swing up at all", 90th percentile within 20 % of their costs (measured upright 0.00 / 0.04)
    percentiles = numbers["percentiles"]
    for name in ("i2c", "ilqr", "sqp"):
        assert 0.5 <= numbers["upright"][name] <= 0.8, name
        assert 5.0 * PENDULUM_BEST < percentiles[name][2] < 6.5 * PENDULUM_BEST, name
    for name in ("me_ilqg", "cem"):
        assert numbers["upright"][name] <= 0.05, name
        assert percentiles[name][2] < 1.2 * costs[name], name
