"""The package's import graph: module sizes, package-internal imports at module level and inside
functions, and the import cycles (issue 22 items 2 and 3: what the redesign measures itself by).

    python benchmarks/import_graph.py            # table + cycles
    python benchmarks/import_graph.py --json     # machine-readable

A cycle is counted over module-level imports (what Python executes at import time) and, reported
separately, over all imports (function-level ones included).
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "warp_organs"
LAZY_OK = {"pxr", "matplotlib", "dask", "distributed", "pydicom", "nibabel", "manifold3d", "skimage", "pyarrow",
           "tqdm", "atheris", "dicompylercore", "scipy", "trimesh"}
"""Third-party modules that may stay lazy (optional extras, or heavy imports only some paths need)."""


def modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        rel = p.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    for p in sorted((ROOT / "kernels").glob("*.py")):
        name = "warp_organs.kernels" + ("" if p.stem == "__init__" else "." + p.stem)
        out[name] = p
    return out


def _resolve(mod: str, node: ast.ImportFrom, is_pkg: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = mod.split(".")
    base = base if is_pkg else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(m: str, tree: ast.AST, is_pkg: bool, mods) -> tuple[set, list]:
    """(module-level imports, imports inside functions) of module ``m``."""
    top, lazy = set(), []

    def visit(node, in_func):
        for ch in ast.iter_child_nodes(node):
            if isinstance(ch, ast.Import):
                names = [a.name for a in ch.names]
            elif isinstance(ch, ast.ImportFrom):
                target = _resolve(m, ch, is_pkg)
                names = [n for n in [target] + [f"{target}.{a.name}" for a in ch.names] if n in mods] or [target]
            elif isinstance(ch, ast.If) and "TYPE_CHECKING" in ast.unparse(ch.test):
                continue  # never executed: annotations only
            else:
                visit(ch, in_func or isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))
                continue
            (lazy.extend if in_func else top.update)(names)

    visit(tree, False)
    return top, lazy


def graph():
    mods = modules()
    top, lazy, lazy_internal = {}, {}, {}
    for m, p in mods.items():
        t, lz = _imports(m, ast.parse(p.read_text()), p.name == "__init__.py", mods)
        top[m] = {n for n in t if n in mods and n != m}
        lazy[m] = lz
        lazy_internal[m] = sorted({n for n in lz if n in mods or n.startswith("warp_organs")})
    return mods, top, lazy, lazy_internal


def cycles(edges: dict[str, set]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]
    sys.setrecursionlimit(10000)

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in edges:
        if v not in index:
            strong(v)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    mods, top, lazy, lazy_int = graph()
    sizes = {m: len(p.read_text().splitlines()) for m, p in mods.items()}
    allx = {m: top[m] | {n for n in lazy_int[m] if n in mods and n != m} for m in mods}
    # a package imports its own submodules by design (re-exports): not a cycle of the pipeline
    def no_pkg(e):
        return {m: {n for n in ns if not n.startswith(m + ".") and not m.startswith(n + ".")} for m, ns in e.items()}
    res = {"modules": len(mods), "over_800": {m: n for m, n in sizes.items() if n > 800},
           "lazy_internal_imports": sum(len(v) for v in lazy_int.values()),
           "lazy_warp_imports": sum(1 for v in lazy.values() for n in v if n == "warp"),
           "lazy_other": sorted({n.split(".")[0] for v in lazy.values() for n in v
                                 if not n.startswith("warp_organs") and n.split(".")[0] not in LAZY_OK | {"warp"}
                                 and n.split(".")[0] not in sys.stdlib_module_names}),
           "cycles_module_level": cycles(no_pkg(top)), "cycles_all_imports": cycles(no_pkg(allx))}
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"modules: {res['modules']}; over 800 lines: " + ", ".join(f"{m} {n}" for m, n in
                                                                  sorted(res["over_800"].items(), key=lambda x: -x[1])))
    print(f"package-internal imports inside functions: {res['lazy_internal_imports']}; `import warp` inside "
          f"functions: {res['lazy_warp_imports']}; other lazy third-party: {', '.join(res['lazy_other']) or '-'}")
    print("cycles (module-level imports): "
          + ("; ".join(" <-> ".join(c) for c in res["cycles_module_level"]) or "none"))
    print("cycles (all imports): " + ("; ".join(" <-> ".join(c) for c in res["cycles_all_imports"]) or "none"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
