"""The learner interface (``ampo_jax.learners``) and the package's import graph: every algorithm's row
names a learner module, each learner's state holds the shared fields and its own only, and no
module of the package imports itself back through another."""

import ast
import dataclasses
import os

import jax
import pytest

from ampo_jax import algorithms, config, envs, learners, loop
from ampo_jax.learners.base import RunState

SRC = os.path.join(os.path.dirname(__file__), "..", "src")
OWN_FIELDS = {"dyna": {"agent", "model", "model_buffer", "adapt"}, "planning": {"model", "plan"},
              "stages": {"model", "slbo"}}


def test_every_row_names_a_learner_and_every_learner_has_presets():
    kinds = {row.learner for row in algorithms.ALGORITHMS.values()}
    assert kinds == set(learners.KINDS) == set(config.LEARNER_PRESETS) == set(OWN_FIELDS)
    assert set(config.LEARNER_CHECKS) <= kinds
    for kind, learner in learners.KINDS.items():
        assert all(callable(f) for f in learner if not isinstance(f, str)), kind


@pytest.mark.parametrize("algo", ["sac", "mbpo", "ampo", "pets", "slbo"])
def test_each_learner_state_holds_the_shared_fields_and_its_own_only(algo):
    cfg = config.resolve("inverted_pendulum", algo, "smoke", {"env_model": "fast"}, seeds=1, epochs=1)
    shapes = jax.eval_shape(loop.make_train(cfg, envs.from_config(cfg)).init, jax.random.PRNGKey(0))
    shared = [f.name for f in dataclasses.fields(RunState)]
    names = [f.name for f in dataclasses.fields(shapes)]
    assert isinstance(shapes, RunState) and names[:len(shared)] == shared
    assert set(names[len(shared):]) == OWN_FIELDS[algorithms.get(algo).learner]
    columns = learners.get(algo).columns(cfg)
    assert len(set(columns)) == len(columns) and columns[:2] == ("seed", "epoch")


def _import_graph() -> dict:
    """module -> the package modules it imports (module level, in functions or under TYPE_CHECKING)."""
    root = os.path.abspath(SRC)
    paths = {}
    for folder, _, files in os.walk(os.path.join(root, "ampo_jax")):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                module = os.path.relpath(path, root)[:-3].replace(os.sep, ".")
                paths[module.removesuffix(".__init__")] = path
    graph = {}
    for module, path in paths.items():
        edges = set()
        for node in ast.walk(ast.parse(open(path).read())):
            if isinstance(node, ast.Import):
                edges |= {a.name for a in node.names if a.name in paths}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    edges.add(full if full in paths else node.module)
        graph[module] = {m for m in edges if m in paths and m != module}
    return graph


def test_the_import_graph_has_no_cycle_and_nothing_imports_the_cli_or_the_bench():
    graph = _import_graph()
    assert len(graph) > 40 and "ampo_jax.learners.dyna" in graph["ampo_jax.learners"]
    state, order = {}, []

    def visit(m, path):
        if state.get(m) == "done":
            return
        assert state.get(m) != "open", "import cycle: " + " -> ".join(path + [m])
        state[m] = "open"
        for n in sorted(graph[m]):
            visit(n, path + [m])
        state[m] = "done"

    for m in sorted(graph):
        visit(m, [])
    top = ("ampo_jax.cli", "ampo_jax.__main__")
    for m, edges in graph.items():
        if m not in top and not m.startswith("ampo_jax.bench"):
            assert not {e for e in edges if e in top or e.startswith("ampo_jax.bench")}, m
