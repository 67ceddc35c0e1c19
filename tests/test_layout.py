"""The package's shape: imports only go down (no loops), and modules import each other at the top.

Read from the source with `ast`, so it holds for every module whether or not a test
imports it. The one exception is the command line (`cantabile_core/cli/`), whose commands
import their machinery when they run so that `cantabile --help` does not pay for torch and
MuJoCo (each such import says its cost).
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cantabile_core", "studio", "web_assets")
LAZY_ALLOWED = ("cantabile_core/cli/",)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules():
    return {module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


def imported(node, known):
    """The package's own modules an import statement names (`from a import b` counts a.b
    when a.b is a module, else a)."""
    names = []
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
        names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in known else node.module for a in node.names]
    return {n for n in names if n in known}


def graph():
    known = modules()
    edges, local = {}, []
    for name, path in known.items():
        tree = ast.parse(path.read_text())
        edges[name] = set()
        for sub in ast.walk(tree):  # every import, at the top or in a function: a loop is a loop
            edges[name] |= imported(sub, known)
        for func in (n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))):
            for sub in ast.walk(func):
                if imported(sub, known):
                    local.append(f"{path.relative_to(ROOT)}:{sub.lineno} imports {sorted(imported(sub, known))}")
    # A package's __init__ importing its own submodules is how it exposes them, not a loop.
    for name in edges:
        edges[name] = {e for e in edges[name] if e != name}
    return edges, local


def test_imports_only_go_down():
    edges, _ = graph()
    state, loops = {}, []

    def visit(node, stack):
        state[node] = "open"
        for nxt in sorted(edges[node]):
            if nxt.startswith(node + ".") and known_init(node):
                continue  # a package importing its own parts
            if state.get(nxt) == "open":
                loops.append(" -> ".join(stack[stack.index(nxt):] + [nxt]) if nxt in stack else f"{node} -> {nxt}")
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    def known_init(name):
        return (ROOT / Path(*name.split(".")) / "__init__.py").exists()

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    assert not loops, "import loops:\n" + "\n".join(loops)


def test_the_package_imports_its_own_modules_at_the_top():
    _, local = graph()
    local = [line for line in local if not line.startswith(LAZY_ALLOWED)]
    assert not local, "function-local imports of the package's own modules:\n" + "\n".join(local)
