"""The import graph points down only (A <- B: B may import A):

    values <- problem/tasks <- inference <- factors <- graph <- estep <- em <- edges (cli, studies, ...)

and tasks import nothing of graph, the E-step or EM. Checked on every import statement of the package,
module-level or inside a function, from the source (no import is executed)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "i2c_fg"

#: The layer of each module (dotted name below i2c_fg; a package's entry covers its submodules).
LAYERS = {
    "values": ["_checks", "gaussian", "policy", "kernels", "_callbacks"],  # kernels: compiled small dense algebra
    "problem": ["problem", "tasks", "rollout", "lqr"],
    "inference": ["inference"],
    "factors": ["factors"],
    "graph": ["graph", "nonlinear_graph"],
    # the baselines need only the problem layer; EM's convergence phase uses their Gauss-Newton recursion
    "estep": ["estep", "baselines"],
    "em": ["em", "covariance", "converge", "multistart"],
    "edges": ["evaluate", "plant", "plotting", "mpc", "estimation", "sweep", "sweeps", "studies",
              "cli", "output", "__main__", "__init__"],
}
ORDER = list(LAYERS)
#: Within the problem layer, tasks are descriptions: they may not reach the solver at all.
FORBIDDEN_FOR_TASKS = ("graph", "estep", "em", "factors", "inference")


def _layer(module: str) -> str:
    head = module.split(".")[0]
    for layer, modules in LAYERS.items():
        if head in modules:
            return layer
    raise AssertionError(f"module i2c_fg.{module} has no layer: add it to LAYERS")


def _module_of(path: Path) -> list[str]:
    return list(path.relative_to(PACKAGE).with_suffix("").parts)


def _imports(source: str, module: list[str]) -> list[tuple[str, int]]:
    """(imported i2c_fg module, line) for every import of the package in the source of ``module``
    (its dotted parts below i2c_fg, e.g. ["factors", "cost"] or ["tasks", "__init__"])."""
    package = module[:-1]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
            elif node.module and (node.module == "i2c_fg" or node.module.startswith("i2c_fg.")):
                base = []
                node_module = node.module.removeprefix("i2c_fg").lstrip(".")
                targets = [node_module] if node_module else [a.name for a in node.names]
                found += [(t, node.lineno) for t in targets]
                continue
            else:
                continue
            if node.module:
                found.append((".".join([*base, node.module]), node.lineno))
            else:
                found += [(".".join([*base, a.name]), node.lineno) for a in node.names]
        elif isinstance(node, ast.Import):
            found += [(a.name.removeprefix("i2c_fg."), node.lineno) for a in node.names
                      if a.name.startswith("i2c_fg.")]
    return [(_existing(t), line) for t, line in found if t]


def _existing(target: str) -> str:
    """The module an import reaches: ``from . import name`` may name an attribute of the package."""
    parts = target.split(".")
    while parts:
        path = PACKAGE.joinpath(*parts)
        if path.with_suffix(".py").exists() or path.is_dir():
            return ".".join(parts)
        parts.pop()
    return "__init__"


def test_imports_point_down_only():
    wrong = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = _module_of(path)
        module = ".".join(parts)
        mine = _layer(module)
        for target, line in _imports(path.read_text(), parts):
            theirs = _layer(target)
            if ORDER.index(theirs) > ORDER.index(mine):
                wrong.append(f"{path.relative_to(PACKAGE.parent)}:{line} ({mine}) imports i2c_fg.{target} ({theirs})")
            if module.startswith("tasks") and theirs in FORBIDDEN_FOR_TASKS:
                wrong.append(f"{path.relative_to(PACKAGE.parent)}:{line}: a task imports the solver ({target})")
    assert not wrong, "\n".join(wrong)


def test_the_checker_resolves_imports_and_sees_an_upward_one():
    """The checker has teeth: relative imports resolve to their modules, and an upward one is caught."""
    source = "from ..gaussian import Gaussian\nfrom .base import Keys\nfrom ... import x\nfrom i2c_fg.em import I2C\n"
    found = [t for t, _ in _imports(source, ["factors", "cost"])]
    assert found == ["gaussian", "factors.base", "__init__", "em"]
    assert ORDER.index(_layer("em")) > ORDER.index(_layer("factors.cost"))
