"""The inference-backend study: Gauss-Hermite against cubature (and the rest), accuracy and cost.

Four parts, each writing a figure (PNG) and a table (CSV), summarised in ``summary.md``:

1. ``moments_2d``: moments of the paper's 2-D example, g(x) = [sin(1.5 x_2 + 1) + 0.1 x_1,
   cos(1.5 x_2 + 1) + 0.1 x_1] under x ~ N(0, R(pi/4) diag(0.5, 0.05) R(pi/4)^T), by every backend,
   against the exact moments (closed form, ``example_moments``): mean and covariance errors (Frobenius), the KL
   divergence KL(truth || fit) of the Gaussian fits, function evaluations and time.
2. ``propagation``: one-step and ten-step propagation of beliefs N(tau_0, sigma^2 I) through the
   double cart-pole dynamics from the upright, hanging and a mid-swing state, over sigma.
3. ``control``: i2c on the double cart-pole with each backend: expected cost per EM iteration,
   final planned cost, PyBullet rollout cost and success, time per iteration (normalised to
   linearisation, next to the paper's ratios).
4. ``alpha``: fixed alpha values against the ratio-limited closed-form update.

``quick=True`` shrinks every part (fewer samples, sigmas, iterations; no Gauss-Hermite(4) in
the control part) so the study runs inside the test suite.
"""

from __future__ import annotations

import csv
import time
import warnings
from pathlib import Path

import numpy as np

from .. import inference
from ..em import I2C, FixedAlpha, RatioLimitedAlpha
from ..evaluate import evaluate
from ..tasks import make

#: Time per iteration relative to iLQR in the paper's table; divided by linearisation's 0.35 here.
PAPER_TIME_RATIOS = {"linearize": 0.35, "cubature": 0.03, "gauss_hermite(4)": 0.69}


# ---- part 1: the paper's 2-D example ---------------------------------------------------------

def example_belief() -> tuple[np.ndarray, np.ndarray]:
    c = s = np.sqrt(0.5)
    R = np.array([[c, -s], [s, c]])
    return np.zeros(2), R @ np.diag([0.5, 0.05]) @ R.T


#: The example's constants: g(x) = [sin(a x_2 + b) + c x_1, cos(a x_2 + b) + c x_1].
EXAMPLE_A, EXAMPLE_B, EXAMPLE_C = 1.5, 1.0, 0.1


def example_function(x: np.ndarray) -> np.ndarray:
    phase = EXAMPLE_A * x[:, 1] + EXAMPLE_B
    return np.stack([np.sin(phase) + EXAMPLE_C * x[:, 0], np.cos(phase) + EXAMPLE_C * x[:, 0]], axis=1)


def example_moments(m: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The exact mean [2] and covariance [2, 2] of example_function(x) under x ~ N(m [2], P [2, 2]).

    The phase theta = a x_2 + b is N(mu, v) with mu = a m_2 + b, v = a^2 P_22, and its characteristic
    function phi(k) = E[exp(i k theta)] = exp(i k mu - k^2 v / 2) gives every trigonometric moment:

        E[cos theta] + i E[sin theta] = phi(1),
        E[cos^2 theta] = (1 + Re phi(2)) / 2,   E[sin^2 theta] = (1 - Re phi(2)) / 2,
        E[sin theta cos theta] = Im phi(2) / 2.

    With s = [sin theta, cos theta] and y = s + c x_1 [1, 1], Cov(y) = Cov(s) + c (d 1^T + 1 d^T) + c^2 P_11 1 1^T,
    where d = Cov(x_1, s) = a P_12 E[s'(theta)] = a P_12 [E cos theta, -E sin theta] (Stein's lemma: x_1 and
    theta are jointly Gaussian with Cov(x_1, theta) = a P_12).
    """
    a, b, c = EXAMPLE_A, EXAMPLE_B, EXAMPLE_C
    mu, v = a * m[1] + b, a * a * P[1, 1]
    phi1, phi2 = np.exp(1j * mu - v / 2), np.exp(2j * mu - 2 * v)
    E_s = np.array([phi1.imag, phi1.real])
    second = 0.5 * np.array([[1.0 - phi2.real, phi2.imag], [phi2.imag, 1.0 + phi2.real]])  # E[s s^T]
    d = a * P[0, 1] * np.array([phi1.real, -phi1.imag])
    ones = np.ones(2)
    cov = (second - np.outer(E_s, E_s) + c * (np.outer(d, ones) + np.outer(ones, d))
           + c * c * P[0, 0] * np.outer(ones, ones))
    return E_s + c * m[0], cov


def monte_carlo_truth(g, m, P, samples: int, seed: int, chunk: int = 1_000_000):
    """Plain Monte Carlo mean and covariance of g(x), in chunks (Welford-free: sums of centred chunks)."""
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(P)
    n, mean, M2 = 0, None, None
    for start in range(0, samples, chunk):
        size = min(chunk, samples - start)
        y = g(m + rng.standard_normal((size, m.shape[0])) @ L.T)
        cm = y.mean(0)
        c2 = (y - cm).T @ (y - cm)
        if mean is None:
            n, mean, M2 = size, cm, c2
        else:  # combine chunk statistics (Chan et al.)
            delta = cm - mean
            total = n + size
            mean = mean + delta * size / total
            M2 = M2 + c2 + np.outer(delta, delta) * n * size / total
            n = total
    return mean, M2 / (n - 1)


def gaussian_kl(m0, S0, m1, S1) -> float:
    """KL(N(m0, S0) || N(m1, S1))."""
    k = m0.shape[0]
    L1 = np.linalg.cholesky(S1)
    A = np.linalg.solve(L1, np.linalg.cholesky(S0))
    d = np.linalg.solve(L1, m1 - m0)
    logdet = 2 * (np.log(np.diag(L1)).sum() - np.log(np.diag(np.linalg.cholesky(S0))).sum())
    return float(0.5 * (np.sum(A**2) + d @ d - k + logdet))


def _timed(fn, repeats: int = 5):
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return out, float(np.median(times))


def _counted(g):
    calls = []

    def counted(x):
        calls.append(x.shape[0])
        return g(x)

    return counted, calls


def moments_2d(quick: bool) -> tuple[list[dict], dict]:
    m, P = example_belief()
    truth = example_moments(m, P)
    methods = {"linearize": inference.Linearize(), "cubature": inference.Cubature(),
               "unscented(1,2,0)": inference.Unscented(1.0, 2.0, 0.0)}
    methods.update({f"gauss_hermite({p})": inference.GaussHermite(p) for p in range(2, 7)})
    methods.update({f"monte_carlo(1e{k})": inference.MonteCarlo(10**k, seed=k) for k in range(2, 6)})
    rows, fits = [], {}
    for name, backend in methods.items():
        g, calls = _counted(example_function)
        (mean, cov, _), seconds = _timed(lambda b=backend, g=g: b.moments(g, m, P))
        rows.append({"method": name, "evaluations": calls[-1], "mean_error": float(np.linalg.norm(mean - truth[0])),
                     "cov_error": float(np.linalg.norm(cov - truth[1])),
                     "kl": gaussian_kl(truth[0], truth[1], mean, cov), "time_us": 1e6 * seconds})
        fits[name] = (mean, cov)
    rng = np.random.default_rng(0)
    samples = example_function(m + rng.standard_normal((5000, 2)) @ np.linalg.cholesky(P).T)
    return rows, {"truth": truth, "fits": fits, "samples": samples}


# ---- part 2: propagation through the double cart-pole dynamics -----------------------------------

STATES = {
    "upright": np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
    "hanging": np.array([0.0, np.pi, np.pi, 0.0, 0.0, 0.0]),
    "mid-swing": np.array([0.3, np.pi / 2, np.pi / 3, 1.0, 3.0, -2.0]),
}


def _propagation_function(task, steps: int):
    dx = task.dim_x

    def g(tau):
        x, u = tau[:, :dx], tau[:, dx:]
        for t in range(steps):
            x = task.dynamics(x, u, t)
        return x

    return g


def propagation(quick: bool) -> list[dict]:
    task = make("double_cartpole")
    sigmas = np.logspace(-3, np.log10(0.3), 3 if quick else 7)
    samples = 20_000 if quick else 200_000
    backends = {"linearize": inference.Linearize(), "cubature": inference.Cubature(),
                "unscented(1,2,0)": inference.Unscented(1.0, 2.0, 0.0), "gauss_hermite(3)": inference.GaussHermite(3)}
    if not quick:
        backends["gauss_hermite(4)"] = inference.GaussHermite(4)
    rows = []
    for steps in (1, 10):
        g = _propagation_function(task, steps)
        for state_name, x in STATES.items():
            m = np.concatenate([x, [0.0]])
            for sigma in sigmas:
                P = sigma**2 * np.eye(7)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    truth = monte_carlo_truth(g, m, P, samples, seed=7)
                    scale = max(np.linalg.norm(truth[1]), 1e-300)
                    for name, backend in backends.items():
                        counted, calls = _counted(g)
                        (mean, cov, _), seconds = _timed(lambda b=backend, f=counted, m=m, P=P: b.moments(f, m, P),
                                                         repeats=2)
                        rows.append({"steps": steps, "state": state_name, "sigma": float(sigma), "method": name,
                                     "evaluations": calls[-1], "mean_error": float(np.linalg.norm(mean - truth[0])),
                                     "cov_error": float(np.linalg.norm(cov - truth[1])),
                                     "relative_cov_error": float(np.linalg.norm(cov - truth[1]) / scale),
                                     "time_ms": 1e3 * seconds / steps})
    return rows


# ---- part 3 and 4: control -----------------------------------------------------------------------------------

def paper_prior(task):
    """The paper's shared control prior for the double cart-pole: N(0.01 randn, 1) (the original research
    code's configuration)."""
    from ..policy import LinearGaussianPolicy

    mu_u = task.settings.control_prior.k
    return LinearGaussianPolicy.open_loop(mu_u, np.eye(1), task.horizon, task.dim_x)


def control(quick: bool) -> tuple[list[dict], dict]:
    """Every backend with the paper's shared settings: Sigma_u = 1, alpha from 20 ratio-limited to 1 %,
    expert controller, 200 iterations (12 quick), then the task's 10 refining feedback iterations."""
    task = make("double_cartpole")
    iterations = 12 if quick else task.settings.iterations
    backends = {"linearize": inference.Linearize(), "cubature": inference.Cubature(),
                "unscented(1,2,0)": inference.Unscented(1.0, 2.0, 0.0), "gauss_hermite(3)": inference.GaussHermite(3)}
    if not quick:
        backends["gauss_hermite(4)"] = inference.GaussHermite(4, max_points=20_000)
    rows, histories = [], {}
    for name, backend in backends.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            result = I2C(task, inference=backend, control_prior=paper_prior(task)).fit(iterations=iterations)
            ev = evaluate(task, result.policy, rollouts=3 if quick else 20, seed=0, plant="pybullet")
        histories[name] = result.history
        rows.append({"method": name, "iterations": result.history.iterations,
                     "time_per_iteration_s": float(np.median(result.history.time)),
                     "planned_cost": result.posterior.total_cost, "plant_cost_median": float(np.median(ev.costs)),
                     "plant_success": float(np.mean([task.success(s[-1]) for s in ev.states]))})
    base = next(r["time_per_iteration_s"] for r in rows if r["method"] == "linearize")
    for r in rows:
        r["time_vs_linearize"] = r["time_per_iteration_s"] / base
        paper = PAPER_TIME_RATIOS.get(r["method"])
        r["paper_time_vs_linearize"] = paper / PAPER_TIME_RATIOS["linearize"] if paper else ""  # not in the paper
    return rows, histories


def alpha_strategies(quick: bool) -> tuple[list[dict], dict]:
    task = make("double_cartpole")
    iterations = 12 if quick else task.settings.iterations
    strategies = {"EM (ratio-limited closed form)": (20.0, RatioLimitedAlpha(0.99, 1.01))}
    strategies.update({f"fixed {a:g}": (a, FixedAlpha()) for a in ((5.0, 20.0) if quick else (5.0, 20.0, 50.0, 100.0))})
    rows, histories = [], {}
    for name, (alpha, update) in strategies.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                result = I2C(task, inference="cubature", alpha=alpha, alpha_update=update,
                             control_prior=paper_prior(task)).fit(iterations=iterations)
            except Exception as error:  # a fixed alpha can diverge: that is a result of the study
                rows.append({"strategy": name, "final_alpha": alpha, "planned_cost": float("nan"),
                             "failed": str(error)})
                continue
        histories[name] = result.history
        rows.append({"strategy": name, "final_alpha": float(result.alpha), "planned_cost": result.posterior.total_cost,
                     "failed": ""})
    return rows, histories


# ---- outputs ------------------------------------------------------------------------------------------------

def _write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _markdown(rows: list[dict], columns: list[str]) -> str:
    def cell(v):
        if isinstance(v, float):
            return f"{v:.3g}" if v == v else "-"
        return str(v) if v != "" else "-"

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r[c]) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def run(out: Path, quick: bool = False, progress: bool = True) -> dict:
    """Run the whole study and write figures, CSV tables and summary.md to ``out``; return the tables."""
    from .. import plotting

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = print if progress else (lambda *a, **k: None)
    tables = {}
    say("1/4 moments of the 2-D example")
    tables["moments_2d"], extra = moments_2d(quick)
    plotting.save(plotting.moment_ellipses(extra["samples"], extra["truth"], extra["fits"],
                                           ["linearize", "cubature", "gauss_hermite(4)", "monte_carlo(1e3)"]),
                  out / "moments_2d.png")
    say("2/4 propagation through the double cart-pole dynamics")
    tables["propagation"] = propagation(quick)
    plotting.save(plotting.propagation_errors(tables["propagation"]), out / "propagation.png")
    say("3/4 i2c on the double cart-pole per backend")
    tables["control"], histories = control(quick)
    plotting.save(plotting.curves(np.arange(1, max(h.iterations for h in histories.values()) + 1),
                                  {k: _pad(h.cost, max(h.iterations for h in histories.values()))
                                   for k, h in histories.items()},
                                  "EM iteration", "expected cost", logy=True, title="double cart-pole"),
                  out / "convergence.png")
    say("4/4 fixed alpha against EM alpha")
    tables["alpha"], alpha_histories = alpha_strategies(quick)
    n = max((h.iterations for h in alpha_histories.values()), default=1)
    plotting.save(plotting.curves(np.arange(1, n + 1), {k: _pad(h.cost, n) for k, h in alpha_histories.items()},
                                  "EM iteration", "expected cost", logy=True, title="alpha strategy (cubature)"),
                  out / "alpha.png")
    for name, rows in tables.items():
        _write_csv(out / f"{name}.csv", rows)
    (out / "summary.md").write_text(_summary(tables, quick))
    return tables


def _pad(values: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([values, np.full(n - values.shape[0], np.nan)])


def _summary(tables: dict, quick: bool) -> str:
    prop = [r for r in tables["propagation"] if r["state"] == "mid-swing"]
    sigma_max = max(r["sigma"] for r in prop)
    prop_rows = [r for r in prop if r["sigma"] == sigma_max]
    return "\n\n".join([
        "# Inference-backend study" + (" (quick mode)" if quick else ""),
        "Written by `i2c-fg study inference`" + (" --quick" if quick else "") + ". Figures: `moments_2d.png`, "
        "`propagation.png`, `convergence.png`, `alpha.png`; full tables in the CSV files beside this one.",
        "## 1. Moments of the paper's 2-D example (truth: exact closed form)",
        _markdown(tables["moments_2d"], ["method", "evaluations", "mean_error", "cov_error", "kl", "time_us"]),
        f"## 2. Propagation through the double cart-pole dynamics (mid-swing, sigma = {sigma_max:.3g})",
        _markdown(prop_rows, ["steps", "method", "evaluations", "mean_error", "relative_cov_error", "time_ms"]),
        "## 3. i2c on the double cart-pole",
        _markdown(tables["control"], ["method", "iterations", "time_per_iteration_s", "time_vs_linearize",
                                      "paper_time_vs_linearize", "planned_cost", "plant_cost_median",
                                      "plant_success"]),
        "## 4. Fixed alpha against EM alpha (cubature)",
        _markdown(tables["alpha"], ["strategy", "final_alpha", "planned_cost", "failed"]),
    ]) + "\n"
