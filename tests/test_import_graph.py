"""The package's import graph: layers one way, no cycles, no function-local imports dodging either.

Layers, lowest first: the core plugin (``mrmel_sb3/*.py``) ← the eco-driving task (``mrmel_sb3.ecodriving``)
← the experiments (``mrmel_sb3.experiments``) ← the command line (``mrmel_sb3.experiments.cli`` and
``mrmel_sb3.__main__``, which runs it). A module may import its own layer and the layers below it. The graph
is read with :mod:`ast` from the source (module-level and function-local imports), not from what an import
loads.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "mrmel_sb3"

#: Third-party modules a function may import, each with why it is not imported at module level.
LOCAL_IMPORTS_ALLOWED: dict[str, str] = {
    "libsumo": "the sumo extra; imported when a simulation starts, so the task's modules load without SUMO",
    "traci": "the sumo extra; the GUI / TraCI path of a simulation, and its exception types",
    "sumo": "the sumo extra (eclipse-sumo): where SUMO_HOME is, looked up once",
    "ray": "the ray extra; only the Ray backend needs it",
    "tqdm": "the experiments extra; the core's progress-bar callback imports it when a bar is shown",
    "matplotlib": "the experiments extra; plotting only (also keeps a headless import free of a backend)",
    "tensorboard": "the experiments extra; reading event files for the plots only",
}
#: The command line: the top layer (``python -m mrmel_sb3`` runs it too).
CLI_MODULES = frozenset({"mrmel_sb3.experiments.cli", "mrmel_sb3.__main__"})


@dataclass(frozen=True)
class Import:
    """One import statement's target, as written in a project module."""

    source: str  #: the importing module
    target: str  #: the imported module (a project module: the longest existing prefix)
    line: int
    local: bool  #: inside a function
    type_checking: bool  #: under ``if TYPE_CHECKING:``


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES: dict[str, Path] = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _targets(module: str, node: ast.Import | ast.ImportFrom, is_package: bool) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level:  # relative: resolve against the importing module's package
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        name = ".".join([*base, *([node.module] if node.module else [])])
    else:
        name = node.module or ""
    # ``from package import submodule`` imports the submodule
    return [name, *(f"{name}.{a.name}" for a in node.names if f"{name}.{a.name}" in MODULES)]


def _imports() -> tuple[list[Import], list[Import]]:
    """Imports of project modules and function-local imports of third-party modules, over the package."""
    project: list[Import] = []
    third_party: list[Import] = []
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        local: set[int] = set()
        guarded: set[int] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                local |= {id(n) for n in ast.walk(node) if isinstance(n, ast.Import | ast.ImportFrom)}
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                guarded |= {id(n) for n in ast.walk(node) if isinstance(n, ast.Import | ast.ImportFrom)}
        for node in ast.walk(tree):
            if not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            for target in _targets(module, node, path.name == "__init__.py"):
                top = target.split(".")[0]
                if top != "mrmel_sb3":
                    if id(node) in local and top not in sys.stdlib_module_names:
                        third_party.append(Import(module, target, node.lineno, True, False))
                    continue
                while target not in MODULES and "." in target:
                    target = target.rsplit(".", 1)[0]
                if target != module:
                    project.append(Import(module, target, node.lineno, id(node) in local, id(node) in guarded))
    return project, third_party


PROJECT_IMPORTS, THIRD_PARTY_LOCAL_IMPORTS = _imports()


def layer(module: str) -> int:
    """0 core, 1 eco-driving task, 2 experiments, 3 command line.

    :param module: a dotted module name of the package
    """
    if module in CLI_MODULES:
        return 3
    parts = module.split(".")
    if len(parts) > 1 and parts[1] == "ecodriving":
        return 1
    if len(parts) > 1 and parts[1] == "experiments":
        return 2
    return 0


def test_the_graph_is_read() -> None:
    """The parse sees the package (guards the other tests against passing on an empty graph)."""
    assert {"mrmel_sb3", "mrmel_sb3.policies", "mrmel_sb3.ecodriving.vec_env", "mrmel_sb3.experiments.config"} <= set(
        MODULES
    )
    assert any(i.source == "mrmel_sb3.mixer" and i.target == "mrmel_sb3.policies" for i in PROJECT_IMPORTS)


def test_layers_import_one_way() -> None:
    """The core imports nothing of the task, the task nothing of the experiments, no one the command line."""
    upward = [f"{i.source}:{i.line} imports {i.target}" for i in PROJECT_IMPORTS if layer(i.target) > layer(i.source)]
    assert not upward, upward


def test_no_import_cycles() -> None:
    """No cycle among the project's modules (module-level and function-local imports alike)."""
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for i in PROJECT_IMPORTS:
        if not i.type_checking:
            graph[i.source].add(i.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, cycles


def test_no_function_local_import_of_a_project_module() -> None:
    """A project module is imported at module level (a local import hides a cycle or a layer breach)."""
    local = [f"{i.source}:{i.line} imports {i.target}" for i in PROJECT_IMPORTS if i.local]
    assert not local, local


def test_function_local_third_party_imports_are_optional_dependencies() -> None:
    """Inside a function only the optional dependencies of :data:`LOCAL_IMPORTS_ALLOWED` are imported."""
    other = [
        f"{i.source}:{i.line} imports {i.target}"
        for i in THIRD_PARTY_LOCAL_IMPORTS
        if i.target.split(".")[0] not in LOCAL_IMPORTS_ALLOWED
    ]
    assert not other, other


CORE_WITHOUT_EXTRAS = textwrap.dedent(
    """
    import sys

    # The extras' modules are unavailable: an import of any of them raises ImportError.
    for name in ("libsumo", "traci", "sumolib", "yaml", "matplotlib", "ray", "tensorboard", "pettingzoo"):
        sys.modules[name] = None

    import mrmel_sb3
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from mrmel_sb3 import ConstantExpert, MRMELPolicy, MRMELVecEnv, ZeroExpert

    env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=2, seed=0), [ZeroExpert(1), ConstantExpert(0.5, name="push")])
    model = PPO(MRMELPolicy, env, n_steps=8, batch_size=16, n_epochs=1, device="cpu", seed=0)
    model.learn(16)
    loaded = sorted(n for n in sys.modules if n.startswith("mrmel_sb3."))
    assert not [n for n in loaded if n.startswith(("mrmel_sb3.ecodriving", "mrmel_sb3.experiments"))], loaded
    print("OK", model.num_timesteps)
    """
)


@pytest.mark.timeout(600)
def test_core_needs_no_extra() -> None:
    """``import mrmel_sb3`` and ``PPO(MRMELPolicy, MRMELVecEnv(...))`` on Pendulum with every extra blocked."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run(
        [sys.executable, "-c", CORE_WITHOUT_EXTRAS], capture_output=True, text=True, env=env, timeout=600, check=False
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "OK 16"
