"""Hand-made mutants of the contour validation and the fill rules: how many the tests kill.

Each mutant is one textual change of the package (a rule weakened, a comparison flipped, a term
dropped). For each, a clean copy of the committed tree (``git archive HEAD``) gets the change and
the chosen test files run there (``pytest -x -q``, CPU, ``-p no:cacheprovider``); the mutant is
*killed* when some test fails, *survived* when all pass. A mutant whose text is not found is an
error of this table (the code moved): it is reported, not counted.

    python benchmarks/mutants.py                  # all mutants, ~15 min on 2 cores
    python benchmarks/mutants.py --only C3,F2     # some of them
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CONTOUR_TESTS = ["tests/test_contours.py", "tests/hard_cases/test_degenerate_contours.py", "tests/test_rtstruct.py",
                 "tests/test_fuzz_readers.py"]
FILL_TESTS = ["tests/test_fill.py", "tests/test_fill_2d.py", "tests/test_fill_3d.py",
              "tests/hard_cases/test_thin_features.py", "tests/hard_cases/test_radius_ratio.py"]

# id, file, old text, new text, what it breaks, tests
MUTANTS = [
    ("C1", "warp_organs/contours.py", "    if width < min_width:", "    if width < 0.1 * min_width:",
     "sliver rule 10x weaker", CONTOUR_TESTS),
    ("C2", "warp_organs/contours.py", "    if hit:\n        kind, i, j, pt = hit",
     "    if hit and hit[0] == \"crosses\":\n        kind, i, j, pt = hit", "touching / folding contours accepted",
     CONTOUR_TESTS),
    ("C3", "warp_organs/contours.py", "    if area_n < 0:  # clockwise", "    if area_n > 0:  # clockwise",
     "orientation reversed", CONTOUR_TESTS),
    ("C4", "warp_organs/contours.py", "    if len(idx) < 3:", "    if len(idx) < 2:", "2-point contours accepted",
     CONTOUR_TESTS),
    ("C5", "warp_organs/contours.py", "    bad = ~np.isfinite(a).all(axis=1)", "    bad = np.zeros(len(a), bool)",
     "NaN/inf points not named", CONTOUR_TESTS),
    ("C6", "warp_organs/contours.py", "(h > SPIKE_RATIO * np.maximum(base, e_med))",
     "(h > 100 * SPIKE_RATIO * np.maximum(base, e_med))", "spike rule 100x weaker", CONTOUR_TESTS),
    ("C7", "warp_organs/contours.py", "big = (np.abs(a) > _MAX_ABS).any(axis=1)",
     "big = (np.abs(a) > 1e3 * _MAX_ABS).any(axis=1)", "coordinates beyond 1e9 mm accepted", CONTOUR_TESTS),
    ("C8", "warp_organs/contours.py", "keep = np.concatenate([[True], step > _DUP_REL * diag])",
     "keep = np.concatenate([[True], step > -1.0])", "repeated points kept", CONTOUR_TESTS),
    ("F1", "kernels/fill.py", "        need = r + rule.opt_ir[o]\n", "        need = r\n",
     "rule 3 without the repulsion field ir", FILL_TESTS),
    ("F2", "kernels/fill.py", "        if wp.length(closest - c) < clearance * (1.0 - OVERLAP_TOL):",
     "        if wp.length(closest - c) < 0.5 * clearance:", "rule 3 clearance halved", FILL_TESTS),
    ("F3", "kernels/fill.py",
     "            if grids.id[s] != skip:\n                dmin = (r + grids.rad[s]) * (1.0 - OVERLAP_TOL)",
     "            if grids.id[s] != skip:\n                dmin = (r + grids.rad[s]) * 0.7",
     "rule 2 allows 30 % overlap", FILL_TESTS),
    ("F4", "kernels/fill.py", "    c = p + u * (rule.alpha * (rp + r))\n",
     "    c = p + u * (1.6 * rule.alpha * (rp + r))\n", "birth distance 1.6 alpha (R + Rc)", FILL_TESTS),
    ("F5", "kernels/fill.py", "        if ray.result:\n            return False\n    q = wp.mesh_query_point_no_sign",
     "        if ray.result and False:\n            return False\n    q = wp.mesh_query_point_no_sign",
     "rule 3 inside test dropped (segment may cross the wall)", FILL_TESTS),
    ("F6", "kernels/fill.py", "    if level_a != level_b:\n        return level_a < level_b",
     "    if level_a != level_b:\n        return level_a > level_b", "adaptive: smaller particles first", FILL_TESTS),
    ("F7", "warp_organs/filling/batch.py", "                if pgrids.max_overlap() <= cfg.overlap_tol:",
     "                if True:", "relaxation stops before the overlaps are resolved", FILL_TESTS),
]


def run_mutant(m, tree: Path, timeout: float) -> tuple[str, float, str]:
    mid, rel, old, new, _what, tests = m
    f = tree / rel
    text = f.read_text()
    if text.count(old) != 1:
        return "NOT FOUND", 0.0, f"{rel}: the text occurs {text.count(old)} times"
    f.write_text(text.replace(old, new))
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    t0 = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                           cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        f.write_text(text)
        return "killed (timeout)", time.perf_counter() - t0, ""
    finally:
        pass
    f.write_text(text)
    dt = time.perf_counter() - t0
    failed = [ln for ln in r.stdout.splitlines() if ln.startswith("FAILED") or ln.startswith("ERROR")]
    return ("killed" if r.returncode != 0 else "SURVIVED"), dt, (failed[0][:150] if failed else "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default=None, help="comma-separated mutant ids")
    ap.add_argument("--timeout", type=float, default=900.0)
    args = ap.parse_args(argv)
    todo = [m for m in MUTANTS if args.only is None or m[0] in args.only.split(",")]
    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                         text=True).stdout.strip()
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    print(f"# mutants of {rev} (git archive HEAD), pytest -x on CPU; {stamp}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="mutants_") as tmp:
        tree = Path(tmp)
        subprocess.run(f"git archive HEAD | tar -x -C {tree}", shell=True, cwd=ROOT, check=True)
        # warp_organs.kernels is the top-level kernels/ (a package-dir mapping): link it into the copy,
        # else an editable install of the checkout would serve its own, unmutated kernels
        (tree / "warp_organs" / "kernels").symlink_to(tree / "kernels", target_is_directory=True)
        probe = subprocess.run([sys.executable, "-c", "import warp_organs.kernels as k; print(k.__file__)"],
                               cwd=tree, env=dict(os.environ, PYTHONPATH=str(tree)), capture_output=True, text=True)
        if not probe.stdout.strip().startswith(str(tree)):
            print(f"the copy imports kernels from {probe.stdout.strip() or probe.stderr[-300:]}, not {tree}")
            return 2
        base = run_mutant(("base", "pyproject.toml", "[project]", "[project]", "", CONTOUR_TESTS + FILL_TESTS),
                          tree, args.timeout)
        print(f"unmutated tree: {base[0]} ({base[1]:.0f} s) {base[2]}", flush=True)
        if base[0] != "SURVIVED":
            print("the unmutated tree fails its tests: no mutant result would mean anything")
            return 2
        for m in todo:
            res, dt, why = run_mutant(m, tree, args.timeout)
            rows.append((m[0], m[4], res, dt, why))
            print(f"{m[0]:4s} {res:17s} {dt:6.0f} s  {m[4]}" + (f"  <- {why}" if why else ""), flush=True)
    counted = [r for r in rows if r[2] != "NOT FOUND"]
    killed = sum(r[2].startswith("killed") for r in counted)
    print(f"killed {killed} of {len(counted)} mutants" + (f" ({len(rows) - len(counted)} not found)"
                                                        if len(counted) < len(rows) else ""))
    return 0 if killed == len(counted) == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
