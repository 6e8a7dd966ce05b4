"""The package's imports (issue 22 item 2): no import cycle between modules, counting imports inside
functions too, and package-internal imports at the top of each module except in the modules
listed here, each with its reason (benchmarks/import_graph.py measures the same graph)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

LAZY_INTERNAL_OK = {
    "warp_organs._util": "errors imported where raised: _util is imported by errors' users before errors is",
    "warp_organs.deform.result": "SimulationResult.displacement_field / .contours reach the output stage, "
                                 "downstream of deform: a lazy import keeps deform below output",
    "warp_organs.filling.batch": "the fill kernels compile only when a fill runs (Warp stays lazy for filling)",
    "warp_organs.filling.driver": "same",
    "warp_organs.filling.grids": "same",
    "warp_organs.filling.relax": "the relaxation uses the engine (downstream of filling)",
    "warp_organs.filling.cli": "USD output (downstream) only when -o is a .usd file",
    "warp_organs.scene.cli": "the bundled scenes package, found at call time",
    "warp_organs.scene.objects": "fill looked up at call time: tests and sweeps patch warp_organs.filling.driver.fill",
    "warp_organs.scene.polygon": "same",
    "warp_organs.scene.patient": "read_rtstruct looked up at call time: tests patch warp_organs.contours.rtstruct",
    "warp_organs.studies.fuzz": "the readers under fuzz are imported by the targets that drive them",
    "warp_organs.studies.structure_sets": "benchmark children import only the stage they measure",
    "warp_organs.studies.throughput": "each benchmark case imports only the stages it times",
    "warp_organs.studies.throughput_measure": "same",
}


def _graph():
    spec = importlib.util.spec_from_file_location("_import_graph", ROOT / "benchmarks" / "import_graph.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("_import_graph", mod)
    spec.loader.exec_module(mod)
    return mod


def test_no_import_cycles():
    g = _graph()
    mods, top, lazy, lazy_int = g.graph()
    allx = {m: top[m] | {n for n in lazy_int[m] if n in mods and n != m} for m in mods}
    no_pkg = {m: {n for n in ns if not n.startswith(m + ".") and not m.startswith(n + ".")} for m, ns in allx.items()}
    assert g.cycles(no_pkg) == []


def test_package_internal_imports_at_the_top():
    g = _graph()
    _, _, _, lazy_int = g.graph()
    lazy = {m for m, v in lazy_int.items() if v}
    assert lazy <= set(LAZY_INTERNAL_OK), sorted(lazy - set(LAZY_INTERNAL_OK))
