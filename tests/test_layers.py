"""The package layering, checked on the source: imports run one way, cli → pipeline → model → sim.

- sim/ imports nothing of ecd above it; model/ imports only sim/; pipeline/ imports model/ and sim/.
- Inside pipeline/, the roles are layered too: util < womd < store < {synth, viz} < {episodes, tokens, training}
  < the stages (top-level pipeline/*.py) < {workflows, bench}; rooms of one floor do not import
  each other, and no stage imports another stage (what two stages share lives in a room below).
- cli imports pipeline; from model/ and sim/ it may import only classes (enums, error types, used
  as option types or caught), never functions or modules: no simulator or model is built in cli.
Every import counts, function-local and TYPE_CHECKING ones included.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYER = {"sim": 0, "model": 1, "pipeline": 2, "cli": 3}
PIPELINE_ROLE = {
    "util": 0, "womd": 1, "store": 2, "synth": 3, "viz": 3, "episodes": 4, "tokens": 4, "training": 4, "stage": 5,
    "workflows": 6, "bench": 6,
}  # fmt: skip


def _imports(tree: ast.AST) -> list[tuple[str, list[str], int]]:
    """(module, imported names, line) of every absolute import in a module."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.module, [a.name for a in node.names], node.lineno))
    return out


def _pipeline_role(module: str) -> str:
    """pipeline.store.loader -> store; pipeline.evaluate -> stage."""
    parts = module.split(".")
    if len(parts) == 1:
        return "stage"  # `from pipeline import evaluate`: names are resolved by the caller
    return parts[1] if parts[1] in PIPELINE_ROLE else "stage"


def _stage(module: str) -> str | None:
    """The stage a module is (pipeline.evaluate -> evaluate; pipeline.evaluate.x -> evaluate), or None."""
    parts = module.split(".")
    return parts[1] if len(parts) >= 2 and _pipeline_role(module) == "stage" else None


def violations(source: str, module: str) -> list[str]:
    """Edges of `module` (dotted name, e.g. sim.env, cli) that break the layering."""
    tree = ast.parse(source)
    here = module.split(".")[0]
    bad = []
    for target, names, line in _imports(tree):
        top = target.split(".")[0]
        if top not in LAYER:
            continue  # stdlib, third party, tests' helpers
        where = f"{module}:{line} imports {target}"
        if LAYER[top] > LAYER[here]:
            bad.append(f"{where} (up the layers)")
        elif here == "cli" and top in ("sim", "model"):
            if not names:
                bad.append(f"{where} (cli may import only classes from {top}/)")
                continue
            mod = importlib.import_module(target)
            for name in names:
                if not isinstance(getattr(mod, name, None), type):
                    bad.append(f"{where}.{name} (cli may import only classes from {top}/; go through pipeline)")
        elif here == "pipeline" and top == "pipeline":
            src_role = _pipeline_role(module)
            if target == "pipeline" and names:  # from pipeline import <stage or subpackage>
                dsts = [f"pipeline.{n}" for n in names]
            else:
                dsts = [target]
            for dst in dsts:
                role = _pipeline_role(dst)
                if PIPELINE_ROLE[role] > PIPELINE_ROLE[src_role]:
                    bad.append(f"{where} (pipeline/{src_role} may not import pipeline/{role})")
                elif PIPELINE_ROLE[role] == PIPELINE_ROLE[src_role] and role != src_role:
                    bad.append(f"{where} (across: pipeline/{src_role} and pipeline/{role})")
                elif role == "stage" == src_role and _stage(dst) != _stage(module):
                    bad.append(f"{where} (stage to stage: pipeline/{_stage(module)}.py and pipeline/{_stage(dst)}.py)")
    return bad


def _modules() -> list[tuple[Path, str]]:
    files = [REPO / "cli.py"]
    for pkg in ("sim", "model", "pipeline"):
        files += sorted((REPO / pkg).rglob("*.py"))
    out = []
    for f in files:
        rel = f.relative_to(REPO).with_suffix("")
        parts = list(rel.parts[:-1]) if rel.name == "__init__" else list(rel.parts)
        out.append((f, ".".join(parts)))
    return out


def test_every_import_runs_down_the_layers():
    modules = _modules()
    assert len(modules) > 60  # the walk found the packages
    bad = [v for f, m in modules for v in violations(f.read_text(), m)]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    ("module", "source", "why"),
    [
        ("sim.env", "from pipeline.util.input_error import InputError", "up the layers"),
        ("sim.env", "def f():\n    import model.network\n", "up the layers"),
        ("model.network", "from pipeline.store.loader import ScenarioStore", "up the layers"),
        ("cli", "from sim.env import Simulator\nfrom sim.closed_loop import rollout", "only classes"),
        ("cli", "import sim.config", "only classes"),
        ("pipeline.store.loader", "from pipeline.evaluate import summarize", "may not import pipeline/stage"),
        ("pipeline.viz.scene_picture", "from pipeline.synth.generate import synth", "across"),
        ("pipeline.evaluate", "from pipeline.bench.sim_bench import run", "may not import pipeline/bench"),
        ("pipeline.util.atomic", "from pipeline import tokenise", "may not import pipeline/stage"),
        ("pipeline.train_il", "from pipeline.evaluate import EvalConfig", "stage to stage"),
        ("pipeline.merge", "from pipeline import evaluate", "stage to stage"),
        ("pipeline.ingest", "def f():\n    from pipeline.synthesize import run\n", "stage to stage"),
        ("pipeline.episodes.episode_runner", "from pipeline.tokens.shards import load_shards", "across"),
        ("pipeline.tokens.shards", "from pipeline.evaluate import run", "may not import pipeline/stage"),
        ("pipeline.workflows.quickstart", "from pipeline.bench.ppo_bench import run", "across"),
    ],
)
def test_the_check_catches_each_kind_of_bad_edge(module, source, why):
    found = violations(source, module)
    assert found and why in found[0], found


def test_the_check_allows_the_intended_edges():
    assert not violations("from sim.choices import Dynamics\nfrom sim.errors import UserError", "cli")
    assert not violations("from pipeline.store.loader import ScenarioStore\nimport torch", "pipeline.evaluate")
    assert not violations("from pipeline.tokenise import TokeniseConfig", "pipeline.bench.model_bench")
    assert not violations("from pipeline import evaluate, train_il", "pipeline.workflows.quickstart")
    assert not violations("from pipeline.episodes.episode_runner import validate", "pipeline.train_ppo")
    assert not violations("from pipeline.viz.sweep import plot_sweep", "pipeline.episodes.tables")
    assert not violations("from sim.scenario import Scenario", "model.tokens")


def test_cli_commands_are_thin():
    """Each command's body (after its docstring) is short: options -> config -> run -> echo."""
    tree = ast.parse((REPO / "cli.py").read_text())
    commands = [f for f in tree.body if isinstance(f, ast.FunctionDef) and f.decorator_list]
    assert len(commands) >= 15
    for fn in commands:
        body = fn.body[1:] if isinstance(fn.body[0], ast.Expr) else fn.body  # drop the docstring
        lines = body[-1].end_lineno - body[0].lineno + 1
        assert lines <= 25, f"cli.{fn.name}: {lines} lines"
        built = {n.func.id for n in ast.walk(fn) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
        assert not built & {"Simulator", "EasyChauffeur", "ScenarioStore"}, fn.name


def test_pyproject_lists_every_package():
    """A package missing from [tool.setuptools] packages would be left out of a non-editable install."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join(p.parent.relative_to(REPO).parts)
        for top in ("sim", "model", "pipeline")
        for p in (REPO / top).rglob("__init__.py")
    }
    assert found == listed, (sorted(found - listed), sorted(listed - found))
