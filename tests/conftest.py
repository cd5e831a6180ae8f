"""Shared fixtures: random linear problems as both reference arrays and library objects."""

from __future__ import annotations

import i2c_fg as i2c
from i2c_fg.graph import ControlGraph

from reference import LinearProblem  # noqa: E402


def to_task(p: LinearProblem) -> i2c.Task:
    dynamics = i2c.LinearDynamics(p.A, p.B, c=p.c, noise_cov=p.N)
    cost = i2c.QuadraticCost(p.z, p.W, terminal_target=p.zT, terminal_weight=p.WT)
    return i2c.Task(dynamics, cost, i2c.Gaussian(p.m0, p.P0), p.T)


def to_prior(p: LinearProblem) -> i2c.LinearGaussianPolicy:
    return i2c.LinearGaussianPolicy(p.K, p.k, p.Spi)


def to_graph(p: LinearProblem) -> ControlGraph:
    return ControlGraph.from_task(to_task(p), to_prior(p), p.alpha)
