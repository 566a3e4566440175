"""Checks the package layout: module sizes, layering, import cycles, private names across layers.

    python tools/check_layout.py        # exit status 1 and one line per finding on failure

The layers, bottom up (README, "Layout"): ``values`` (fingerprints, concreteness),
``defaults`` (chunk sizes) and ``native_library`` (the compiled kernels' loader), then
``kinematics``, ``problems``, ``solvers``, ``io``, then the top-level modules (``screening``,
``refinement``, ``objective``, ``scene_check``, ``scenes``, ``testing``, the package itself), then
``cli``. A module imports only from its own layer or the layers below, at module level and
inside functions alike (an import inside a function hides a dependency, it does not remove
it). Between modules there is no import cycle, counting imports inside functions, and no
module uses a private (``_``-prefixed) name of another module: a name shared between modules is
a plain name (the package's public API is what ``jaxstab`` and its documented modules
export).

No function is longer than ``MAX_FUNCTION_LINES`` lines of code (its docstring not counted),
except those listed in ``tools/long_functions.txt`` with the length they had when the limit
came: such a function may shrink, never grow, and leaves the list once it fits (the check
says so). ``--update-long`` rewrites the list from the tree (only for shrinking entries).
"""

from __future__ import annotations

import ast
import pathlib
import sys

MAX_LINES = 600
MAX_FUNCTION_LINES = 80
RANK = {
    **{"values": 0, "defaults": 0, "native_library": 0},
    **{"kinematics": 1, "problems": 2, "solvers": 3, "io": 4, "cli": 6},
}
TOP = 5

ROOT = pathlib.Path(__file__).resolve().parent.parent
PKG = ROOT / "jaxstab"


def module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def layer(mod: str) -> str:
    parts = mod.split(".")
    if len(parts) == 1:
        return "top"
    return parts[1] if parts[1] in RANK else "top"


def rank(mod: str) -> int:
    return RANK.get(layer(mod), TOP)


def _type_checking(node) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def imports(tree: ast.Module, own: str, modules: set[str]):
    """``(top_level, lazy)``: lists of ``(target module, imported name or None, line)``."""
    top, lazy = [], []
    skip = set()
    for node in tree.body:
        if _type_checking(node):
            skip.update(id(n) for n in ast.walk(node))

    def resolve(node):  # (the package's imports are all absolute)
        out = []
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            base = node.module
            for a in node.names:
                sub = f"{base}.{a.name}"
                if sub in modules:
                    out.append((sub, None, node.lineno))
                elif base in modules:
                    out.append((base, a.name, node.lineno))
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name in modules:
                    out.append((a.name, None, node.lineno))
        return out

    top_nodes = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if id(node) in skip or not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        (top if id(node) in top_nodes else lazy).extend(resolve(node))
    return top, lazy


packages: set[str] = set()
LONG_LIST = pathlib.Path(__file__).resolve().parent / "long_functions.txt"


def function_lengths(tree: ast.Module, mod: str):
    """``(qualified name, lines of code without the docstring, line)`` of every function."""
    out = []

    def walk(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}.{child.name}"
                if not isinstance(child, ast.ClassDef):
                    n = child.end_lineno - child.lineno + 1
                    body = child.body
                    if (
                        body
                        and isinstance(body[0], ast.Expr)
                        and isinstance(body[0].value, ast.Constant)
                        and isinstance(body[0].value.value, str)
                    ):
                        n -= body[0].end_lineno - body[0].lineno + 1
                    out.append((name, n, child.lineno))
                walk(child, name)
            else:
                walk(child, prefix)

    walk(tree, mod)
    return out


def read_long_list() -> dict[str, int]:
    if not LONG_LIST.exists():
        return {}
    out = {}
    for line in LONG_LIST.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, n = line.split()
            out[name] = int(n)
    return out


def private(name) -> bool:
    """A ``_``-prefixed name that is not a dunder."""
    return bool(name) and name.startswith("_") and not name.startswith("__")


def main(argv) -> int:
    verbose = "--verbose" in argv
    files = sorted(PKG.rglob("*.py"))
    names = {module_name(f): f for f in files}
    packages.update(module_name(f) for f in files if f.name == "__init__.py")
    modules = set(names)
    findings, notes = [], []
    graph: dict[str, set[str]] = {}
    allowed = read_long_list()
    lengths: dict[str, int] = {}
    for mod, f in names.items():
        text = f.read_text()
        n_lines = len(text.splitlines())
        if n_lines > MAX_LINES:
            findings.append(f"{mod}: {n_lines} lines (at most {MAX_LINES})")
        tree = ast.parse(text)
        top, lazy = imports(tree, mod, modules)
        graph[mod] = {t for t, _, _ in top + lazy if t != mod}
        for name, n, line in function_lengths(tree, mod):
            lengths[name] = n
            limit = max(MAX_FUNCTION_LINES, allowed.get(name, 0))
            if n > limit:
                findings.append(
                    f"{mod}:{line}: {name} has {n} lines of code (at most {limit}"
                    + (", its length in tools/long_functions.txt)" if name in allowed else ")")
                )
        for target, name, line in top:
            if mod not in ("jaxstab", "jaxstab.__main__") and rank(target) > rank(mod):
                findings.append(
                    f"{mod}:{line}: imports {target} of a higher layer "
                    f"({layer(target)} above {layer(mod)})"
                )
            if private(name) and target != mod:
                findings.append(f"{mod}:{line}: uses the private name {name} of {target}")
        for target, name, line in lazy:
            if private(name) and target != mod:
                findings.append(f"{mod}:{line}: uses the private name {name} of {target}")
            if mod not in ("jaxstab", "jaxstab.__main__") and rank(target) > rank(mod):
                findings.append(
                    f"{mod}:{line}: imports {target} of a higher layer inside a function "
                    f"({layer(target)} above {layer(mod)})"
                )
        # private attributes of another layer's module bound by `from pkg import mod as alias`
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    if sub in modules:
                        aliases[a.asname or a.name] = sub
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and private(node.attr)
                and aliases[node.value.id] != mod
                and f"{aliases[node.value.id]}.{node.attr}" not in modules
            ):
                findings.append(
                    f"{mod}:{node.lineno}: uses the private name {node.attr} of "
                    f"{aliases[node.value.id]}"
                )
    for name in sorted(allowed):
        if name not in lengths:
            findings.append(f"tools/long_functions.txt: {name} is not in the tree any more")
        elif lengths[name] <= MAX_FUNCTION_LINES:
            findings.append(f"tools/long_functions.txt: {name} fits now ({lengths[name]} lines)")
    if "--update-long" in argv:
        keep = {k: min(v, lengths[k]) for k, v in allowed.items() if k in lengths}
        keep = {k: v for k, v in keep.items() if v > MAX_FUNCTION_LINES}
        LONG_LIST.write_text(
            f"# Functions longer than {MAX_FUNCTION_LINES} lines of code when the limit came "
            "(tools/check_layout.py): they may shrink, never grow.\n"
            + "".join(f"{k} {v}\n" for k, v in sorted(keep.items()))
        )
        print(f"wrote {LONG_LIST.name}: {len(keep)} functions")
        return 0
    # import cycles, counting imports inside functions (a package's __init__ importing its
    # modules is not one)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if t in packages and m.startswith(t + "."):
                continue
            if state.get(t) == 1:
                findings.append("import cycle: " + " -> ".join(stack[stack.index(t) :] + [t]))
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    for line in findings:
        print(line)
    if verbose:
        for line in notes:
            print("note:", line)
    print(f"{len(names)} modules, {len(findings)} findings")
    return 1 if findings else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
