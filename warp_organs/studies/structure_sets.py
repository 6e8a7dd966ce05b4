"""Reconstruct every ROI of a structure set and tabulate cost and accuracy.

Sources: an RTSTRUCT (every ROI with closed contours, or ``--roi A,B``), a label volume
(``.nii``/``.nii.gz``: every non-zero label, or ``--label 5,2``), or a synthetic stack of
:mod:`warp_organs.contours.phantoms_rt` (``--synthetic body|tube|sparse``). Each ROI runs in its own child
process (one at a time), so ``peak MB`` is that ROI's own peak resident set (VmHWM of the
child: imports + data + fit + tessellation), ``base MB`` the child's RSS just before the fit, and
a runaway ROI is stopped by ``--timeout`` [s] and an address-space limit ``--max-gb``
(``RLIMIT_AS``) without taking the machine down.

Per ROI: slices, contours, points; the method ``fit_surface`` chose and why; the report's errors
(a) contour -> surface, (b) the surface's section on each slice plane -> contour, (c) between
slices, each max / p95 [mm]; the mesh volume against the contour slab volume (sum over slices of
the even-odd contour area x slab thickness, computed here from the contours); for label volumes
also the voxel volume; seconds of ``fit_surface`` + ``tessellate`` (wall, and the child's CPU
time, which a busy machine inflates less); peak MB. With ``--check``,
(a) and (b) are measured again here, independently of the report, on the tessellated mesh: the
mesh's own planar section on each slice (trimesh) against the contour edges, both ways, in the
plane (samples every 0.25 mm, exact point-to-segment distances).

    python benchmarks/structure_set.py STRUCT.dcm [--roi BODY,Heart]
    python benchmarks/structure_set.py labels.nii.gz --label 5,2,3 --names 5=liver,2=kidney_r
    python benchmarks/structure_set.py --synthetic body --out body.csv
    python benchmarks/structure_set.py --synthetic tube --one-core   # children pinned to one CPU

Writes a Markdown table to stdout; ``--out X.csv`` / ``X.json`` also writes every field.
Lengths are millimetres, volumes millilitres in the table (mm^3 in CSV/JSON), times seconds.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

TOTALSEG_NAMES = {1: "spleen", 2: "kidney_right", 3: "kidney_left", 4: "gallbladder", 5: "liver",
                  6: "stomach", 7: "pancreas", 18: "small_bowel", 19: "duodenum", 20: "colon",
                  21: "urinary_bladder"}
"""Label names of TotalSegmentator's ``total`` task (v2) for the labels the README uses."""

ERR_KEYS = ("contour_to_surface", "surface_to_contour", "between_slices")


# ------------------------------------------------------------------------------- loading

def _names_arg(spec: str | None) -> dict[int, str]:
    """``"5=liver,2=kidney"`` or a CSV file with ``id,label[,hemisphere]`` columns."""
    if not spec:
        return {}
    p = Path(spec)
    if p.is_file():
        out = {}
        with open(p, newline="") as fh:
            for row in csv.DictReader(fh):
                name = row.get("label") or row.get("name") or ""
                hemi = row.get("hemisphere")
                out[int(row["id"])] = f"{name}_{hemi}" if hemi and hemi not in ("B", "") else name
        return out
    out = {}
    for item in spec.split(","):
        k, _, v = item.partition("=")
        out[int(k)] = v.strip()
    return out


def _canonical_image(path: str):
    """The NIfTI image reoriented to the closest canonical (RAS) axes, so its slices are axial."""
    import nibabel as nib

    return nib.as_closest_canonical(nib.load(path))


def list_items(args) -> list[dict]:
    """The ROIs to reconstruct: one dict per ROI (what a worker needs to load it)."""
    items = []
    if args.synthetic:
        if args.synthetic == "body":
            items.append({"kind": "synthetic", "name": "body", "label": "body outline (150 x 800, arms)"})
        elif args.synthetic == "tube":
            items.append({"kind": "synthetic", "name": "tube", "label": "branching tube (colon-like)"})
        elif args.synthetic == "body_max":
            items.append({"kind": "synthetic", "name": "body_max", "label": "body outline (200 x 1000, arms)"})
        elif args.synthetic == "tube_max":
            items.append({"kind": "synthetic", "name": "tube_max",
                          "label": "branching tube (165 slices, 397 contours)"})
        elif args.synthetic == "sparse":
            from warp_organs.contours.phantoms_rt import SPARSE_SHAPES

            for s in SPARSE_SHAPES:
                items.append({"kind": "synthetic", "name": "sparse:" + s, "label": f"sparse {s}"})
        else:
            raise SystemExit(f"--synthetic must be body, tube, sparse, body_max or tube_max, got {args.synthetic!r}")
        return items
    src = args.source
    if src is None:
        raise SystemExit("give a SOURCE file (RTSTRUCT .dcm or label volume .nii/.nii.gz) or --synthetic")
    low = src.lower()
    if low.endswith(".nii") or low.endswith(".nii.gz"):
        import numpy as np

        names = dict(TOTALSEG_NAMES) if "example_seg" in Path(src).name else {}
        names.update(_names_arg(args.names))
        if args.label:
            labels = [int(v) for v in str(args.label).split(",")]
        else:
            from warp_organs.contours.labels import label_values

            labels = label_values(_canonical_image(src))
        img = _canonical_image(src)
        data = np.asanyarray(img.dataobj)
        vox = abs(float(np.linalg.det(img.affine[:3, :3])))
        for lab in labels:
            n = int(np.count_nonzero(np.rint(data) == lab))
            items.append({"kind": "label", "path": src, "roi": int(lab),
                          "label": names.get(int(lab), f"label {lab}"), "voxel_mm3": n * vox})
        return items
    from warp_organs import list_rois

    wanted = None if not args.roi else [r.strip() for r in args.roi.split(",")]
    rois = list_rois(src)
    for info in rois:
        if wanted is not None and info.name not in wanted and str(info.number) not in wanted:
            continue
        if info.n_contours == 0 and wanted is None:
            continue
        items.append({"kind": "rtstruct", "path": src, "roi": info.name, "label": info.name})
    unknown = [w for w in (wanted or []) if not any(w in (i.name, str(i.number)) for i in rois)]
    if unknown or not items:
        avail = ", ".join(f"{i.name} ({i.n_contours} contours)" for i in rois)
        raise SystemExit(f"{src}: no ROI named {', '.join(unknown) or args.roi!r}; ROIs: {avail}")
    return items


def load_stack(item: dict):
    """The ContourStack of one item."""
    kind = item["kind"]
    if kind == "rtstruct":
        from warp_organs import read_rtstruct

        return read_rtstruct(item["path"], roi=item["roi"])
    if kind == "label":
        from warp_organs import read_label_contours

        return read_label_contours(_canonical_image(item["path"]), label=item["roi"])
    from warp_organs.contours import phantoms_rt as P

    name = item["name"]
    if name == "body":
        return P.body_outline_stack()
    if name == "tube":
        return P.branching_tube_stack()
    if name == "body_max":  # the largest stack the study covers: 200 slices x 1,000 points per contour
        return P.body_outline_stack(n_slices=200, n_points=1000)
    if name == "tube_max":  # the most contours the study covers: up to 400
        return P.branching_tube_stack(slice_mm=2.1)
    if name.startswith("sparse:"):
        return P.sparse_polygon_stack(name.split(":", 1)[1])
    raise ValueError(f"unknown synthetic stack {name!r}")


# ----------------------------------------------------------------------- independent check

def _closed_samples(p, step: float):
    """Points along the closed polyline ``p`` (N, 2), at most ``step`` [mm] apart, vertices included."""
    import numpy as np

    q = np.vstack([p, p[:1]])
    d = np.diff(q, axis=0)
    L = np.linalg.norm(d, axis=1)
    n = np.maximum(1, np.ceil(L / step).astype(int))
    t = np.concatenate([np.arange(k) / k for k in n])
    e = np.repeat(np.arange(len(p)), n)
    return q[e] + t[:, None] * d[e]


def _edge_samples(A, B, step: float):
    """Points every <= ``step`` [mm] along the segments ``A[i] -> B[i]`` (both ends of each
    segment included) and the segment each point lies on."""
    import numpy as np

    L = np.linalg.norm(B - A, axis=1)
    n = np.maximum(1, np.ceil(L / step).astype(int))
    t = np.concatenate([np.arange(k + 1) / k for k in n])
    e = np.repeat(np.arange(len(A)), n + 1)
    return A[e] + t[:, None] * (B[e] - A[e]), e


def _dist_to_segments(q, A, B, step: float):
    """Exact distance [mm] of each point ``q`` (m, 2) to the nearest segment ``A[i] -> B[i]``:
    candidates are the segments of the 8 nearest of the segments' samples ``step`` mm apart."""
    import numpy as np
    from scipy.spatial import cKDTree

    ref, ee = _edge_samples(A, B, step)
    k = min(8, len(ref))
    _, nn = cKDTree(ref).query(q, k=k)
    nn = nn.reshape(len(q), k)
    cand = ee[nn]
    a0, ab = A[cand], (B - A)[cand]
    w = np.clip(np.einsum("mkj,mkj->mk", q[:, None, :] - a0, ab)
                / np.maximum(np.einsum("mkj,mkj->mk", ab, ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(q[:, None, :] - (a0 + w[..., None] * ab), axis=2).min(axis=1)


def mesh_check(mesh, stack, step: float = 0.25) -> dict:
    """(a) and (b) measured on a triangle mesh, independently of any fit report.

    On each slice plane the mesh's own section (trimesh) is compared with the slice's contour
    polylines, both ways, in the plane: (a) contour edges sampled every ``step`` mm -> exact
    distance to the section's segments; (b) section segments sampled every ``step`` mm -> exact
    distance to the contour edges. A slice whose section is empty counts in
    ``chk_empty_sections`` and gives (a) = inf. Returns max / p95 [mm] of each and the z of the
    worst sample.
    """
    import numpy as np
    import trimesh

    zs = stack.zs
    da, za, db, zb, empty = [], [], [], [], 0
    secs, to3d, _ = trimesh.intersections.mesh_multiplane(mesh, [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], zs)
    for s, seg, T in zip(stack.slices, secs, to3d):
        A = np.concatenate([np.asarray(p, np.float64) for p in s.polygons])
        B = np.concatenate([np.roll(np.asarray(p, np.float64), -1, axis=0) for p in s.polygons])
        cs, _ = _edge_samples(A, B, step)
        if seg is None or len(seg) == 0:
            empty += 1
            da.append(np.full(len(cs), np.inf))
            za.append(np.full(len(cs), s.z))
            continue
        seg = np.asarray(seg, np.float64).reshape(-1, 2)  # in the plane's own 2D frame
        seg = trimesh.transform_points(np.column_stack([seg, np.zeros(len(seg))]), T)[:, :2]
        SA, SB = seg[0::2], seg[1::2]
        sp, _ = _edge_samples(SA, SB, step)
        db.append(_dist_to_segments(sp, A, B, step))
        zb.append(np.full(len(sp), s.z))
        da.append(_dist_to_segments(cs, SA, SB, step))
        za.append(np.full(len(cs), s.z))
    out = {"chk_empty_sections": int(empty)}
    for key, d, z in (("a", da, za), ("b", db, zb)):
        d = np.concatenate(d) if d else np.zeros(0)
        z = np.concatenate(z) if z else np.zeros(0)
        out[f"chk_{key}_max"] = float(d.max()) if d.size else float("nan")
        out[f"chk_{key}_p95"] = float(np.percentile(d, 95, method="higher")) if d.size else float("nan")
        out[f"chk_{key}_worst_z"] = float(z[np.argmax(d)]) if d.size else float("nan")
    return out


# ------------------------------------------------------------------------------- worker

def _rss_mb() -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _peak_mb() -> float:
    """This process's peak resident set [MB]: VmHWM, which starts afresh at exec. (``ru_maxrss``
    does not: Linux carries the peak of the forked parent's copy across exec, so a child of a
    big process, e.g. pytest after many tests, would report the parent's size.)"""
    h = _hwm_mb(os.getpid())
    if h is not None:
        return h
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _get(obj, *names):
    for n in names:
        if obj is None:
            return None
        obj = getattr(obj, n, None)
    return obj


def worker(item: dict, opts: dict) -> dict:
    """Load, fit, tessellate and measure one ROI (runs in the child process)."""
    import resource

    if opts.get("max_gb"):
        lim = int(float(opts["max_gb"]) * 1024 ** 3)
        resource.setrlimit(resource.RLIMIT_AS, (lim, lim))
    if opts.get("one_core") and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    row = {"roi": item["label"], "kind": item["kind"]}
    try:

        import warp_organs as wo
        from warp_organs.contours.phantoms_rt import contour_slab_volume

        stack = load_stack(item)
        row.update(slices=len(stack), contours=stack.polygon_count, points=stack.n_points)
        row["slab_mm3"] = contour_slab_volume(stack)
        if item.get("voxel_mm3") is not None:
            row["voxel_mm3"] = item["voxel_mm3"]
        row["base_mb"] = _rss_mb()
        print("@@PRE " + json.dumps(row), flush=True)
        kw = {"method": opts.get("method") or "auto"}
        if opts.get("tolerance") is not None:
            kw["tolerance_mm"] = float(opts["tolerance"])
        t0, c0 = time.perf_counter(), time.process_time()
        surf = wo.fit_surface(stack, **kw)
        t1 = time.perf_counter()
        mesh = surf.tessellate()
        t2 = time.perf_counter()
        row.update(fit_s=t1 - t0, tess_s=t2 - t1, seconds=t2 - t0, cpu_s=time.process_time() - c0)
        rep = getattr(surf, "report", None)
        row["method"] = _get(rep, "method") or type(surf).__name__
        row["reason"] = _get(rep, "reason") or ""
        for key, short in zip(ERR_KEYS, "abc"):
            st = _get(rep, "errors", key)
            for f in ("max_mm", "p95_mm", "rms_mm", "worst_slice", "worst_z"):
                v = _get(st, f)
                row[f"{short}_{f}"] = None if v is None else float(v)
        if row.get("a_max_mm") is None:  # old report: data-point distances only
            v = _get(rep, "max_error_mm")
            row["vertex_max_mm"] = None if v is None else float(v)
        vol = _get(rep, "volume_mm3")
        row["volume_mm3"] = float(vol) if vol is not None else float(mesh.volume)
        row["mesh_volume_mm3"] = float(mesh.volume)
        rs = _get(rep, "slab_volume_mm3")
        row["report_slab_mm3"] = None if rs is None else float(rs)
        row["faces"] = int(len(mesh.faces))
        row["watertight"] = bool(mesh.is_watertight)
        row["peak_mb"] = _peak_mb()
        if opts.get("check"):
            tc = time.perf_counter()
            row.update(mesh_check(mesh, stack))
            row["check_s"] = time.perf_counter() - tc
        row["status"] = "ok"
    except MemoryError as e:
        row["status"] = f"MemoryError ({e})"[:200]
    except Exception as e:  # report and go on with the next ROI
        row["status"] = f"{type(e).__name__}: {e}"[:300]
    row.setdefault("peak_mb", _peak_mb())
    return row


def _hwm_mb(pid: int) -> float | None:
    """Peak resident set (VmHWM) of a running process [MB], None when unreadable."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def run_item(item: dict, opts: dict, timeout: float) -> dict:
    """Run :func:`worker` for one item in a fresh child process; the row it returns.

    A child that runs past ``timeout`` [s] is killed; its row then says so and keeps what the
    child had printed before the fit (slices, contours, points, slab volume) and the largest
    VmHWM seen while it ran.
    """
    import signal
    import tempfile

    env = dict(os.environ)
    if opts.get("threads"):
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
            env[k] = str(opts["threads"])
    cmd = [sys.executable, "-m", "warp_organs.studies.structure_sets", "--_worker",
           json.dumps({"item": item, "opts": opts})]
    t0 = time.perf_counter()
    peak = None
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        p = subprocess.Popen(cmd, stdout=out, stderr=err, text=True, env=env)
        timed_out = False
        while p.poll() is None:
            h = _hwm_mb(p.pid)
            if h is not None:
                peak = h if peak is None else max(peak, h)
            if time.perf_counter() - t0 > timeout:
                p.send_signal(signal.SIGKILL)
                p.wait()
                timed_out = True
                break
            time.sleep(0.2)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    pre = {}
    for line in reversed(stdout.splitlines()):
        if line.startswith("@@ROW ") and not timed_out:
            return json.loads(line[6:])
        if line.startswith("@@PRE ") and not pre:
            pre = json.loads(line[6:])
    row = {"roi": item["label"], "kind": item["kind"], **pre, "peak_mb": peak}
    if timed_out:
        row.update(status=f"timeout after {timeout:g} s", seconds=None)
    else:
        tail = (stderr or stdout or "").strip().splitlines()[-3:]
        row.update(status=f"child exited {p.returncode} ({' | '.join(tail)[:200]})",
                   seconds=time.perf_counter() - t0)
    return row


# ------------------------------------------------------------------------------- table

def _f(v, fmt="{:.3g}"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return fmt.format(v)


def _vol(v):
    """A volume [mm^3] as mL: 4 significant digits, whole mL from 1 L up."""
    if not v:
        return "-"
    ml = v / 1e3
    return f"{ml:.0f}" if abs(ml) >= 1000 else f"{ml:.4g}"


def _pair(row, key):
    a, b = row.get(f"{key}_max_mm"), row.get(f"{key}_p95_mm")
    if a is None and b is None:
        return "-"
    return f"{_f(a)} / {_f(b)}"


_REASON_ABBREV = (("automatic fallback: ", "fallback: "), ("automatic: ", ""),
                  ("branch fitting failed (SurfaceError: ", "branches failed ("),
                  ("the B-spline surface", "spline"))
"""Shorter wording of the report's reason in the Markdown table (CSV/JSON keep it whole)."""


def markdown(rows: list[dict], check: bool = False, reason_width: int = 90) -> str:
    has_vox = any(r.get("voxel_mm3") is not None for r in rows)
    head = ["ROI", "slices", "contours", "points", "method", "reason", "(a) max / p95 mm",
            "(b) max / p95 mm", "(c) max / p95 mm", "volume mL", "slab mL", "vol / slab"]
    if has_vox:
        head += ["voxel mL", "vol / voxel"]
    head += ["watertight", "s", "CPU s", "peak MB"]
    if check:
        head += ["check (a) max", "check (b) max"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        ok = r.get("status") == "ok"
        reason = (r.get("reason") or "").replace("|", "/").replace("\n", " ")
        for long, short in _REASON_ABBREV:
            reason = reason.replace(long, short)
        if not ok:
            reason = r.get("status", "")
        if len(reason) > reason_width:
            reason = reason[: reason_width - 3] + "..."
        vol, slab, vox = r.get("volume_mm3"), r.get("slab_mm3"), r.get("voxel_mm3")
        cells = [str(r.get("roi")), _f(r.get("slices"), "{}"), _f(r.get("contours"), "{}"),
                 _f(r.get("points"), "{}"), str(r.get("method", "-")) if ok else "failed", reason,
                 _pair(r, "a"), _pair(r, "b"), _pair(r, "c"),
                 _vol(vol), _vol(slab),
                 _f(100 * (vol / slab - 1) if vol and slab else None, "{:+.1f} %")]
        if has_vox:
            cells += [_vol(vox),
                      _f(100 * (vol / vox - 1) if vol and vox else None, "{:+.1f} %")]
        cells += ["yes" if r.get("watertight") else ("no" if ok else "-"), _f(r.get("seconds"), "{:.2f}"),
                  _f(r.get("cpu_s"), "{:.2f}"), _f(r.get("peak_mb"), "{:.0f}")]
        if check:
            cells += [_f(r.get("chk_a_max")), _f(r.get("chk_b_max"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_out(rows: list[dict], path: str) -> None:
    p = Path(path)
    if p.suffix.lower() == ".json":
        p.write_text(json.dumps(rows, indent=1))
        return
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(p, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow(r)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", nargs="?", help="RTSTRUCT .dcm or label volume .nii/.nii.gz")
    ap.add_argument("--roi", help="comma-separated ROI names (or numbers) of an RTSTRUCT")
    ap.add_argument("--label", help="comma-separated label values of a label volume")
    ap.add_argument("--names", help="label names: '5=liver,2=kidney' or a CSV with id,label columns")
    ap.add_argument("--synthetic", choices=("body", "tube", "sparse", "body_max", "tube_max"),
                    help="a synthetic stack instead (body_max: 200 x 1000 points; tube_max: 397 contours)")
    ap.add_argument("--tolerance", type=float, default=None, help="fit_surface tolerance_mm [mm]")
    ap.add_argument("--method", default="auto", choices=("auto", "spline", "branches", "implicit"))
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per ROI (default 300)")
    ap.add_argument("--max-gb", type=float, default=6.0, help="address-space limit per ROI [GB] (0: none)")
    ap.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads per child (default 1)")
    ap.add_argument("--one-core", action="store_true",
                    help="pin each child to one CPU (the lowest it may use), like taskset -c N")
    ap.add_argument("--check", action="store_true", help="measure (a) and (b) again on the mesh here")
    ap.add_argument("--out", help="also write every field to this .csv or .json")
    ap.add_argument("--from-json", nargs="+", metavar="JSON",
                    help="print one table of the rows of earlier --out X.json files (runs nothing)")
    ap.add_argument("--_worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._worker:
        spec = json.loads(args._worker)
        row = worker(spec["item"], spec["opts"])
        print("@@ROW " + json.dumps(row), flush=True)
        return 0
    if args.from_json:
        rows = [r for f in args.from_json for r in json.loads(Path(f).read_text())]
        print(markdown(rows, check=any("chk_a_max" in r for r in rows)))
        return 0
    items = list_items(args)
    opts = {"method": args.method, "tolerance": args.tolerance, "max_gb": args.max_gb or None,
            "threads": args.threads, "one_core": args.one_core, "check": args.check}
    rows = []
    for it in items:
        row = run_item(it, opts, args.timeout)
        rows.append(row)
        print(f"# {row.get('roi')}: {row.get('status')} ({_f(row.get('seconds'), '{:.2f}')} s, "
              f"{_f(row.get('peak_mb'), '{:.0f}')} MB)", file=sys.stderr, flush=True)
    print(markdown(rows, check=args.check))
    if args.out:
        write_out(rows, args.out)
    return 0 if all(r.get("status") == "ok" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
