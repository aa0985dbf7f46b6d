"""The package layout: every module imports on its own, the import graph has no cycle, and
``systems`` (dynamics) and the neutral ``nlc_registry`` depend on nothing of the learning side."""
import ast
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("nlc_registry", "systems", "falsifiers", "nlc", "benchmarks")


def _modules():
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            yield ".".join(parts[:-1] if parts[-1] == "__init__" else parts), f


def _imports(name: str, path: pathlib.Path) -> set:
    """Project modules that ``name`` imports anywhere in its file (lazy imports included)."""
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                stem = base[: len(base) - node.level + 1]
                mod = ".".join(stem + ([node.module] if node.module else []))
            else:
                mod = node.module
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        out |= {t for t in targets if t.split(".")[0] in PACKAGES}
    return out


def _graph():
    mods = dict(_modules())
    return {m: {t for t in _imports(m, f) if t in mods and t != m} for m, f in mods.items()}


def test_no_import_cycle():
    graph = _graph()
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == "open":
                cycle = stack[stack.index(t):] + [t]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_systems_and_the_registry_know_nothing_of_networks_or_falsifiers():
    for m, deps in _graph().items():
        if m.split(".")[0] in ("systems", "nlc_registry"):
            bad = {d for d in deps if d.split(".")[0] in ("nlc", "falsifiers", "benchmarks")}
            assert not bad, f"{m} imports {sorted(bad)}"
        if m.split(".")[0] == "falsifiers":
            assert not {d for d in deps if d.split(".")[0] in ("nlc", "benchmarks")}, m
        if m.split(".")[0] != "benchmarks":
            assert not {d for d in deps if d.split(".")[0] == "benchmarks"}, f"{m} imports benchmarks"


def test_every_module_imports_alone():
    # one interpreter (torch is imported once); the project's modules are dropped between imports,
    # so each is imported first, as a user's script would
    names = [m for m, _ in _modules()]
    code = (
        "import importlib, sys, torch\n"
        f"names = {names!r}\n"
        "pkgs = " + repr(PACKAGES) + "\n"
        "for n in names:\n"
        "    for k in [k for k in sys.modules if k.split('.')[0] in pkgs]:\n"
        "        del sys.modules[k]\n"
        "    importlib.import_module(n)\n"
        "print('ok', len(names))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == f"ok {len(names)}"


def test_the_public_api_is_importable_and_lazy():
    import subprocess
    import sys
    code = ("import sys, nlc; heavy = 'torch' in sys.modules; "
            "names = [getattr(nlc, n) for n in nlc.__all__]; "
            "assert callable(nlc.certify) and callable(nlc.synthesise) and nlc.vnets.names(); print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"  # import nlc alone does not import torch


def test_no_function_in_the_library_is_longer_than_80_lines():
    # a newcomer reads a function whole: past 80 lines (docstring included) it wants splitting
    long = []
    for pkg in ("nlc", "falsifiers"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1
                    if n >= 80:
                        long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long
