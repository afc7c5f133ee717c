"""model_export's import layout: no import loop, hidden or not; lazy imports only where named.

Library modules import downward at module level. Function-level imports are the heavy
third-party libraries (torch and friends), and, in the command modules' ``run``, the torch side
of model_export they drive, so that ``mmrnet --help`` works on a serving-only install.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "model_export"
HEAVY = ("torch", "torchvision", "onnx", "onnxruntime", "pybullet", "matplotlib", "tqdm")
# Packages of model_export that other engineers own (not held to the lazy-import rule here).
OTHERS = (
    "model_export.model",
    "model_export.sim",
    "model_export.data",
    "model_export.risk",
    "model_export.geometry",
)
# Command modules -> the torch-side modules their run() imports.
COMMAND_LAZIES = {
    "model_export.training.cli": {"model_export.training.loop"},
    "model_export.export.cli": {"model_export.checkpoint.load", "model_export.checkpoint.weights"},
    "model_export.evaluation.cli": {"model_export.checkpoint.load"},
    "model_export.study.cli": {"model_export.study.evaluation", "model_export.study.runs"},
    # The torch re-export before quantizing (--group-norm torch).
    "model_export.quantization.cli": {
        "model_export.model",
        "model_export.model.norm",
        "model_export.export.graph",
        "model_export.checkpoint.weights",
    },
}
# Library modules that stay torch-free for a command's options -> the torch side their functions
# import: export_onnx folds a pretrained trunk's BatchNorm.
LIBRARY_LAZIES = {"model_export.export.graph": {"model_export.model.efficientnet_lite"}}


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(target: str, names: list[str], modules: set[str]) -> set[str]:
    """The model_export modules an import statement loads."""
    out = set()
    for name in names:
        if f"{target}.{name}" in modules:
            out.add(f"{target}.{name}")
        elif target in modules:
            out.add(target)
    return out


def _imports() -> tuple[set[str], dict[str, set[str]], dict[str, set[str]], dict[str, set[str]]]:
    """(modules, module-level edges, function-level edges, function-level third-party)."""
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    modules = set(files)
    top: dict[str, set[str]] = {m: set() for m in modules}
    lazy: dict[str, set[str]] = {m: set() for m in modules}
    lazy_external: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in files.items():
        tree = ast.parse(path.read_text())
        functions = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)]
        nested = {id(n) for f in functions for n in ast.walk(f)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                pairs = [(a.name, [""]) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                pairs = [(node.module, [a.name for a in node.names])]
            else:
                continue
            inside = id(node) in nested
            for target, names in pairs:
                if target.startswith("model_export"):
                    edges = _resolve(target, names, modules) if names != [""] else {target}
                    (lazy if inside else top)[module] |= edges - {module}
                elif inside:
                    lazy_external[module].add(target)
    return modules, top, lazy, lazy_external


def _cycle(edges: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(edges.get(m, ())):
            if state.get(n) == 1:
                return [*stack[stack.index(n) :], n]
            if n not in state and (found := visit(n)):
                return found
        state[m] = 2
        stack.pop()
        return None

    for m in sorted(edges):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_import_loop_even_through_function_level_imports() -> None:
    modules, top, lazy, _ = _imports()
    assert _cycle(top) is None
    every = {m: top[m] | lazy[m] for m in modules}
    assert _cycle(every) is None, _cycle(every)


def test_function_level_imports_are_heavy_libraries_or_a_command_driving_torch() -> None:
    modules, _, lazy, lazy_external = _imports()
    for module in sorted(modules):
        if module.startswith(OTHERS):
            continue
        allowed = COMMAND_LAZIES.get(module, set()) | LIBRARY_LAZIES.get(module, set())
        assert lazy[module] <= allowed, module
        assert all(t.split(".")[0] in HEAVY for t in lazy_external[module]), module


def test_every_command_builds_its_options_without_torch() -> None:
    code = (
        "import argparse, importlib, sys\n"
        f"for name in {sorted(COMMAND_LAZIES)!r}:\n"
        "    importlib.import_module(name).add_arguments(argparse.ArgumentParser())\n"
        "importlib.import_module('model_export.study').add_arguments(argparse.ArgumentParser())\n"
        f"heavy = [m for m in {HEAVY!r} if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_the_command_line_loads_on_a_serving_only_install() -> None:
    """`mmrnet --help` (and so `mmrnet serve`) lists every command without the train extra's
    packages, as the serving install and the Docker image have them (a command module that
    imported tqdm at its top broke `mmrnet serve` there)."""
    from service.cli import COMMANDS

    blocked = ("torch", "torchvision", "pybullet", "onnx", "tqdm", "matplotlib", "sklearn")
    code = (
        "import sys\n"
        f"sys.modules.update(dict.fromkeys({blocked!r}))\n"  # each import of them now fails
        "from service.cli import main\n"
        "main(['--help'])\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert all(name in out.stdout for name in COMMANDS), out.stdout
