"""E-step time per time step on random linear Gaussian tasks (dx = 4, du = 2).

Compares the RTS E-step (forward filter + backward RTS), the same forward filter
with GTSAM's elimination as the backward pass, GTSAM's own optimize() + Marginals
on the exported graph, and the dense joint-precision solve. Median of repeats;
run with ``python benchmarks/estep_linear.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import U, X

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from i2c_fg.estep import estep, forward, rts  # noqa: E402

from conftest import to_graph  # noqa: E402
from reference import dense_precision, random_problem  # noqa: E402


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def gtsam_marginals_all(graph) -> None:
    factor_graph = graph.gaussian_factor_graph()
    solution = factor_graph.optimize()
    marginals = gtsam.Marginals(factor_graph, solution)
    for t in range(graph.horizon):
        marginals.jointMarginalCovariance(gtsam.KeyVector([X(t), U(t)]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--dense-limit", type=int, default=1000, help="largest T for the dense solve")
    args = parser.parse_args()
    rows = []
    for T in (60, 250, 1000):
        p = random_problem(np.random.default_rng(T), 4, 2, T=T, noise=0.01)
        graph = to_graph(p)
        fwd = forward(graph)
        jobs = {
            "RTS E-step": (lambda g=graph: estep(g, smoother="rts"), args.repeats),
            "  forward sweep": (lambda g=graph: forward(g), args.repeats),
            "  backward RTS": (lambda f=fwd: rts(f), args.repeats),
            "GTSAM backward pass": (lambda g=graph: estep(g, smoother="gtsam"), max(3, args.repeats // 2)),
            "GTSAM optimize+Marginals": (lambda g=graph: gtsam_marginals_all(g), 3),
        }
        if T <= args.dense_limit:
            jobs["dense precision solve"] = (lambda q=p: dense_precision(q), 1 if T >= 1000 else 3)
        entries = {name: median_time(fn, repeats) for name, (fn, repeats) in jobs.items()}
        rows.append((T, entries))
    names = list(rows[0][1])
    print("E-step time per time step (microseconds), dx = 4, du = 2, median of repeats\n")
    print(f"| {'method':26s} | " + " | ".join(f"T = {T:<5d}" for T, _ in rows) + " |")
    print("|" + "-" * 28 + "|" + "|".join("-" * 11 for _ in rows) + "|")
    for name in names:
        cells = [f"{1e6 * e[name] / T:9.1f}" if name in e else f"{'-':>9s}" for T, e in rows]
        print(f"| {name:26s} | " + " | ".join(cells) + " |")
    rts_1000 = 1e6 * rows[-1][1]["RTS E-step"] / rows[-1][0]
    print(f"\nRTS E-step at T = 1000: {rts_1000:.1f} us per step (target: under 50)")


if __name__ == "__main__":
    main()
