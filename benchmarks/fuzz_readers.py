"""Coverage-guided fuzz of the contour readers: JSON, NPZ and DICOM RTSTRUCT (and the scene loader).

Every input goes through the public reader (:func:`warp_organs.read_contours` /
:func:`warp_organs.list_rois` / :func:`warp_organs.load_scene`) from a file on disk. The property
checked: the reader returns a validated result or raises a
:class:`~warp_organs.errors.WarpOrgansError` subclass, never another exception. A non-typed
exception is a finding: its input is saved under ``--crashes`` (``TARGET-SIGNATURE.bin`` plus a
``.txt`` with the traceback), counted, and the fuzz goes on.

Targets (``--targets``, comma separated, default all):

* ``json``, ``npz``, ``rtstruct``, ``scene`` -- raw bytes of a file, seeded with valid files
  (a small contour stack written by ``ContourStack.write_json`` / ``write_npz``, the bundled
  bladder contours decimated, pydicom's ``rtstruct.dcm``, the shipped scenes);
* ``json_struct``, ``npz_struct``, ``rtstruct_struct`` -- structure-aware: the input bytes drive
  mutations of a valid document (JSON nodes replaced by odd values; NPZ arrays replaced by arrays of
  other dtypes, shapes and values; DICOM elements of the structure set -- ContourData,
  ContourGeometricType, ROINumber, sequences -- changed or removed), which is then written and read.

Engines (``--engine``): ``atheris`` (libFuzzer, coverage of warp_organs, pydicom, zipfile and
numpy's npy reader; ``pip install atheris``), ``random`` (seeded random mutations, no coverage
feedback; what runs where atheris is missing), ``auto`` (atheris when importable). Each target runs
in its own process, one after the other (one core), for ``--seconds`` or ``--runs`` inputs::

    python benchmarks/fuzz_readers.py --seconds 85                # 7 targets x 85 s ~ 10 min
    python benchmarks/fuzz_readers.py --targets npz_struct --runs 2000 --engine random
    python benchmarks/fuzz_readers.py --seconds 85 --out benchmarks/results/fuzz_readers.txt

Prints a table (inputs tried, results, typed errors, findings, coverage) and writes it to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CRASHES = ROOT / "benchmarks" / "results" / "fuzz_crashes"

from warp_organs.studies.fuzz import TARGETS, Stats, Target, run_random  # noqa: E402

_INSTRUMENTED_OURS = {"warp_organs", "warp_organs.contours", "warp_organs.scene",
                      "warp_organs.errors", "warp_organs.contours.base", "warp_organs.contours.validate",
                      "warp_organs.contours.model", "warp_organs.contours.io", "warp_organs.contours.rtstruct",
                      "warp_organs.contours.dicom_check", "warp_organs.scene.config", "warp_organs.scene.loader",
                      "warp_organs.scene.polygon"}
"""warp_organs modules instrumented by the atheris engine (the readers and the scene loader; since the
redesign the contour and scene stages are packages, so their reader / loader modules are named)."""
_INSTRUMENTED_PYDICOM = {"pydicom", "pydicom.filereader", "pydicom.dataset", "pydicom.dataelem", "pydicom.values",
                         "pydicom.valuerep", "pydicom.sequence", "pydicom.charset", "pydicom.fileutil",
                         "pydicom.filebase", "pydicom.tag", "pydicom.datadict", "pydicom.multival",
                         "pydicom.config", "pydicom.misc", "pydicom.uid", "pydicom.errors", "pydicom.hooks"}
"""pydicom modules instrumented: the file reader and the data elements it decodes lazily."""


def _submodules(pkg: str) -> list[str]:
    """Every module name of package ``pkg``, found on disk without importing anything."""
    import importlib.util

    spec = importlib.util.find_spec(pkg)
    root = Path(spec.submodule_search_locations[0])
    out = [pkg]
    for d, _dirs, files in os.walk(root):
        rel = Path(d).relative_to(root)
        prefix = ".".join((pkg,) + rel.parts)
        if rel.parts:
            out.append(prefix)
        out += [f"{prefix}.{f[:-3]}" for f in files if f.endswith(".py") and f != "__init__.py"]
    return out


def run_atheris(target_name: str, work: Path, stats_file: Path, crashes: Path, seconds: float | None,
                runs: int | None):
    import atheris

    # Instrument (for coverage) the readers and what parses for them, not the whole toolkit: the
    # solver, kernels and pydicom's pixel handlers and data dictionaries would only cost start-up time.
    exclude = [m for m in _submodules("warp_organs") if m not in _INSTRUMENTED_OURS]
    exclude += [m for m in _submodules("pydicom") if m not in _INSTRUMENTED_PYDICOM]
    with atheris.instrument_imports(include=["warp_organs", "pydicom", "zipfile", "json", "tomllib"],
                                    exclude=exclude):
        import json as _json  # noqa: F401
        import zipfile  # noqa: F401

        import pydicom  # noqa: F401
        import tomllib  # noqa: F401

        import warp_organs  # noqa: F401
    target = Target(target_name, work)
    stats = Stats(target_name, "atheris", crashes, stats_file)
    corpus = work / "corpus"
    corpus.mkdir(exist_ok=True)
    struct_target = target_name.endswith("_struct")
    for i, s in enumerate(target.seeds):
        (corpus / f"seed{i}").write_bytes(os.urandom(64) if struct_target else s)
    deadline = time.perf_counter() + (seconds if seconds else 1e18)

    def one_input(data: bytes):
        if time.perf_counter() > deadline or (runs is not None and stats.d["inputs"] >= runs):
            stats.save(force=True)
            os._exit(0)
        try:
            stats.record(target.run(data, mutate=False))
        except Exception as e:  # noqa: BLE001  the finding: saved, counted, the fuzz goes on
            stats.finding(target, e)
        stats.save()

    max_len = 512 if struct_target else max(len(s) for s in target.seeds) + 1024
    artifacts = work / "artifacts"  # libFuzzer's own crash / timeout / oom files; the parent copies them
    artifacts.mkdir(exist_ok=True)
    argv = [sys.argv[0], str(corpus), f"-max_len={max_len}", "-timeout=30", "-rss_limit_mb=4096",
            f"-artifact_prefix={artifacts}/{target_name}-", "-print_final_stats=1"]
    atheris.Setup(argv, one_input)
    atheris.Fuzz()


def _worker(args):
    work = Path(args.work)
    stats_file = Path(args.stats)
    crashes = Path(args.crashes)
    if args.engine == "atheris":
        run_atheris(args.worker, work, stats_file, crashes, args.seconds, args.runs)
    else:
        target = Target(args.worker, work)
        stats = Stats(args.worker, "random", crashes, stats_file)
        run_random(target, stats, args.seconds, args.runs, seed=args.seed)


def _engine(name: str) -> str:
    if name != "auto":
        return name
    try:
        import atheris  # noqa: F401
        return "atheris"
    except ImportError:
        return "random"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--targets", default=",".join(TARGETS), help=f"comma-separated, from {', '.join(TARGETS)}")
    ap.add_argument("--seconds", type=float, default=None, help="time per target [s] (default 30 unless --runs)")
    ap.add_argument("--runs", type=int, default=None, help="inputs per target")
    ap.add_argument("--engine", choices=("auto", "atheris", "random"), default="auto")
    ap.add_argument("--crashes", default=str(DEFAULT_CRASHES), help="where reproducers of findings go")
    ap.add_argument("--out", default=None, help="also write the table to this file")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random engine")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--stats", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--work", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.seconds is None and args.runs is None:
        args.seconds = 30.0
    args.engine = _engine(args.engine)
    if args.worker:
        _worker(args)
        return 0
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    for t in targets:
        if t not in TARGETS:
            ap.error(f"unknown target {t!r} (known: {', '.join(TARGETS)})")
    rows = []
    t_all = time.perf_counter()
    for t in targets:
        shm = "/dev/shm" if Path("/dev/shm").is_dir() else None  # the inputs are written to RAM, not disk
        with tempfile.TemporaryDirectory(prefix=f"fuzz_{t}_", dir=shm) as tmp:
            stats_file = Path(tmp) / "stats.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", t, "--engine", args.engine,
                   "--stats", str(stats_file), "--crashes", args.crashes, "--seed", str(args.seed),
                   "--work", tmp]
            if args.seconds is not None:
                cmd += ["--seconds", str(args.seconds)]
            if args.runs is not None:
                cmd += ["--runs", str(args.runs)]
            env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            wall = time.perf_counter() - t0
            cov = ""
            for line in proc.stderr.splitlines():  # libFuzzer: "#1234 ... cov: 567 ft: 890 ..."
                if " cov: " in line:
                    cov = line.split(" cov: ")[1].split()[0]
            if not stats_file.exists():
                print(f"{t}: worker produced no statistics (exit {proc.returncode})\n{proc.stderr[-3000:]}",
                      file=sys.stderr)
                rows.append({"target": t, "engine": args.engine, "inputs": 0, "error": proc.returncode})
                continue
            for art in sorted((Path(tmp) / "artifacts").glob("*")):  # libFuzzer's crash-/timeout-/oom- files
                Path(args.crashes).mkdir(parents=True, exist_ok=True)
                import shutil

                shutil.copy(art, Path(args.crashes) / art.name)
                print(f"{t}: libFuzzer artifact {art.name} -> {args.crashes}", file=sys.stderr)
            st = json.loads(stats_file.read_text())
            st["coverage"] = cov
            st["wall"] = round(wall, 1)
            if proc.returncode not in (0,):
                st["exit"] = proc.returncode
                tail = [ln for ln in proc.stderr.splitlines() if "ERROR" in ln or "==" in ln][-3:]
                st["libfuzzer"] = " | ".join(tail)
            rows.append(st)
            n_findings = sum(f['count'] for f in st['findings'].values())
            print(f"{t:16s} {st['inputs']:8d} inputs in {st['seconds']:6.1f} s  ok {st['ok']:6d}  typed "
                  f"{st['typed']:7d}  skipped {st['skipped']:5d}  findings {n_findings}"
                  + (f"  cov {cov}" if cov else ""), flush=True)
    total = sum(r.get("inputs", 0) for r in rows)
    lines = [f"# fuzz_readers: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, engine {args.engine}, "
             f"Python {platform.python_version()}, {platform.machine()}, one core, "
             f"{'%.0f s' % args.seconds if args.seconds else '%d runs' % args.runs} per target",
             f"# command: python benchmarks/fuzz_readers.py {' '.join(argv if argv is not None else sys.argv[1:])}",
             "target            inputs  seconds       ok     typed  skipped  findings  coverage"]
    for r in rows:
        nf = sum(f["count"] for f in r.get("findings", {}).values())
        lines.append(f"{r['target']:16s} {r.get('inputs', 0):8d} {r.get('seconds', 0):8.1f} {r.get('ok', 0):8d} "
                     f"{r.get('typed', 0):9d} {r.get('skipped', 0):8d} {nf:9d}  {r.get('coverage', '')}")
    lines.append(f"total            {total:8d} {time.perf_counter() - t_all:8.1f}")
    findings = [(r["target"], sig, f) for r in rows for sig, f in r.get("findings", {}).items()]
    if findings:
        lines.append("")
        lines.append("findings (non-typed exceptions; reproducers in " + str(args.crashes) + "):")
        for t, sig, f in findings:
            lines.append(f"  {t}: {sig} x{f['count']}: {f['message'][:160]} -> {f.get('reproducer', '')}")
    failed = [r["target"] for r in rows if "error" in r]
    if failed:
        lines.append(f"WORKER FAILED (no statistics, traceback above): {', '.join(failed)}")
    elif not findings:
        lines.append("findings: none (every input was read or raised a WarpOrgansError)")
    for r in rows:
        if r.get("exit"):
            lines.append(f"  {r['target']}: worker exit {r['exit']}: {r.get('libfuzzer', '')}")
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 1 if findings or failed else 0


if __name__ == "__main__":
    sys.exit(main())
