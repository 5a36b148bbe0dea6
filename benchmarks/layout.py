"""The layout targets of issue 36, checked from the source alone (no import of coopctl).

    python benchmarks/layout.py [--root DIR]

Prints the CLI's size (coopctl/cli.py or the coopctl/cli/ package), every CLI function over 40
lines, every coopctl/ function over 80 lines, every module over 450 lines, every import of a
`_`-prefixed name from another module, the import cycles (strongly connected components larger
than one module, by Tarjan's algorithm over every `import` and `from` in the AST, those inside
functions included) and README.md's line count. Exits 1 if any target is broken.

A function's length is `end_lineno - lineno + 1` of its `def` (decorators left out), nested
functions and methods counted on their own too. An import edge goes to the module it names
(`from coopctl import x` to `coopctl.x` where that is a module, else to the package); the
implicit import of a parent package is not an edge.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

CLI_LINES, CLI_FUNC, FUNC, MODULE, README = 500, 40, 80, 450, 250


def modules(pkg: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every .py under the package (a package is its __init__)."""
    out = {}
    for f in sorted(pkg.rglob("*.py")):
        parts = list(f.relative_to(pkg.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = f
    return out


def imports(name: str, path: Path, tree: ast.AST, known: dict) -> set[str]:
    """The modules of `known` that module `name` imports anywhere in its file."""
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                out |= {a.name} & known.keys()
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")
                up = up[: len(up) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.add(sub if sub in known else base)
    return (out & known.keys()) - {name}


def private_imports(name: str, tree: ast.AST, known: dict) -> list[str]:
    """`from coopctl.x import _y`, or `x._y` on an imported coopctl module x, of another module's private name."""
    out, alias = [], {}
    private = lambda n: n.startswith("_") and not n.startswith("__")
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module in known and node.module != name:
            out += [f"{name}:{node.lineno} imports {node.module}.{a.name}" for a in node.names
                    if private(a.name) and f"{node.module}.{a.name}" not in known]
            alias |= {a.asname or a.name: f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in known}
        elif isinstance(node, ast.Import):
            alias |= {a.asname or a.name: a.name for a in node.names if a.name in known}
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and private(node.attr)
                and alias.get(node.value.id, name) != name and f"{alias[node.value.id]}.{node.attr}" not in known):
            out.append(f"{name}:{node.lineno} uses {alias[node.value.id]}.{node.attr}")
    return out


def sccs(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative), each sorted."""
    index, low, on, stack, out, n = {}, {}, set(), [], [], 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = n
        n += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = n
                    n += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                out.append(sorted(comp))
    return out


def long_functions(tree: ast.AST, limit: int) -> list[tuple[str, int, int]]:
    """(qualified name, first line, length) of every function longer than `limit` lines."""
    out = []

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                q = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    n = child.end_lineno - child.lineno + 1
                    if n > limit:
                        out.append((q, child.lineno, n))
                visit(child, q + ".")
            else:
                visit(child, prefix)

    visit(tree, "")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    root = ap.parse_args().root
    known = modules(root / "coopctl")
    trees = {m: ast.parse(p.read_text(), str(p)) for m, p in known.items()}
    lines = {m: len(p.read_text().splitlines()) for m, p in known.items()}
    is_cli = lambda m: m == "coopctl.cli" or m.startswith("coopctl.cli.")
    broken = []

    cli = sum(n for m, n in lines.items() if is_cli(m))
    print(f"cli: {cli} lines (target <= {CLI_LINES})")
    if cli > CLI_LINES:
        broken.append("cli size")
    print(f"functions over {CLI_FUNC} lines in the CLI, over {FUNC} elsewhere:")
    for m in known:
        limit = CLI_FUNC if is_cli(m) else FUNC
        for q, at, n in long_functions(trees[m], limit):
            print(f"  {known[m].relative_to(root)}:{at} {q}: {n}")
            broken.append(f"{m}.{q}")
    print(f"modules over {MODULE} lines:")
    for m, n in lines.items():
        if n > MODULE:
            print(f"  {known[m].relative_to(root)}: {n}")
            broken.append(m)
    print("imports of another module's private name:")
    for m in known:
        for s in private_imports(m, trees[m], known):
            print(f"  {s}")
            broken.append(s)
    graph = {m: imports(m, known[m], trees[m], known) for m in known}
    cycles = [c for c in sccs(graph) if len(c) > 1]
    print("import cycles (function-level imports included):")
    for c in cycles:
        print("  {" + ", ".join(x.removeprefix("coopctl.") for x in c) + "}")
        broken.append("cycle")
    readme = root / "README.md"
    n = len(readme.read_text().splitlines()) if readme.is_file() else 0
    print(f"README.md: {n} lines (target <= {README})")
    if n > README:
        broken.append("README")
    print(f"{len(broken)} target(s) broken" if broken else "every target met")
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())
