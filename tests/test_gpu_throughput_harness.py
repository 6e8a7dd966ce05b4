"""The issue-9 measuring harness (warp_organs.studies.throughput, run as benchmarks/gpu_throughput.py)
at tiny N: is its in.lj setup LAMMPS's?

LAMMPS in.lj (fcc 0.8442 sigma^-3, cutoff 2.5 sigma, T0 = 1.44, dt = 0.005 tau) prints at step 0
``E_pair = -6.7733681`` per atom and melts to ``T ~ 0.70`` within 50 steps (its stock log); the
harness's free cluster must reproduce those in its interior, have ~55 neighbours within the
cutoff there, conserve energy (NVE) and give finite, self-consistent rates and byte counts.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import warp as wp

import warp_organs.studies.throughput as gt  # the harness of benchmarks/gpu_throughput.py

LAMMPS_EPAIR_STEP0 = -6.7733681
"""in.lj thermo output, step 0, E_pair per atom [eps] (LAMMPS log of bench/in.lj)."""
NEIGHBOURS_INLJ = 4.0 / 3.0 * math.pi * 2.5 ** 3 * 0.8442
"""Mean neighbours within 2.5 sigma at density 0.8442 (55.25)."""


def test_inlj_units_and_lattice():
    # our r0 = 2^(1/6) sigma is the LJ minimum; cutoff 2.5 sigma in units of r0
    assert gt.R0_LJ == pytest.approx(2 ** (1 / 6))
    assert gt.LJ_CUTOFF * gt.R0_LJ == pytest.approx(2.5 * gt.SIGMA)
    x = gt.fcc_cluster(4000, gt.LJ_A)
    assert x.shape == (4000, 3)
    # number density of the central region = 0.8442 sigma^-3 (ball of radius 6 sigma)
    d = np.linalg.norm(x - np.median(x, axis=0), axis=1)
    rho = np.count_nonzero(d < 6.0) / (4 / 3 * np.pi * 6.0 ** 3)
    assert rho == pytest.approx(gt.LJ_RHO, rel=0.05)
    # fcc nearest-neighbour distance a / sqrt(2) = 1.1877 sigma
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(x).query(x, k=2)
    assert np.allclose(dist[:, 1], gt.LJ_A / np.sqrt(2), rtol=1e-9)
    # same lattice and cutoff as LAMMPS: its step-0 pair energy per atom, in the interior
    assert gt.interior_lj_pe(x) == pytest.approx(LAMMPS_EPAIR_STEP0, abs=1e-5)
    nb = gt.mean_neighbours(x, np.full(len(x), gt.R_LJ), gt.LJ_CUTOFF)
    assert nb["interior"] == pytest.approx(54.0)  # the 4 fcc shells inside 2.5 sigma
    assert nb["all"] < nb["interior"]  # surface particles have fewer


def test_inlj_melt_physics(device):
    """100 NVE steps of the harness's in.lj cluster: melt to T ~ 0.7 like LAMMPS, ~55 neighbours
    in the interior, energy conserved and equal to a float64 NumPy sum."""
    from scipy.spatial import cKDTree

    state, solver, dt, params = gt.setup_lj(2000, device)
    assert params["dt_s"] == 0.005 and params["pair_damping"] == 0.0
    lj = solver.terms[0]
    x = state.positions_numpy().astype(np.float64)
    pairs = cKDTree(x).query_pairs(2.6, output_type="ndarray")
    r = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    assert solver.potential_energy(state) == pytest.approx(float(np.sum(lj.potential(r, gt.R0_LJ))), rel=1e-5)
    e0, t0 = gt.lj_energies(solver, state)
    assert t0 == pytest.approx(gt.LJ_T, rel=1e-6)
    solver.simulate(state, dt, 100)
    e1, t1 = gt.lj_energies(solver, state)
    assert math.isfinite(e1)
    assert abs(e1 - e0) < 0.01  # eps per particle (LAMMPS velocity Verlet: 0.008 over 100 steps)
    assert 0.55 < t1 < 0.9  # LAMMPS: 0.703 at step 50, 0.726 at step 100
    nb = gt.mean_neighbours(state.positions_numpy(), state.radii_numpy(), gt.LJ_CUTOFF)
    assert nb["interior"] == pytest.approx(NEIGHBOURS_INLJ, rel=0.10)


def test_harness_rows_and_outputs(device, tmp_path, monkeypatch):
    """main() at tiny N: every row has its parameters, and its counts agree with counts taken
    independently of the harness's arithmetic (issue 21; before, the test recomputed the harness's
    own formulas): the steps with the solver's step counter, the seconds with a clock around each
    timed loop, the springs and list lengths with a cKDTree count and the engine's own list, the
    grid cells with the engine's grid."""
    import time

    from scipy.spatial import cKDTree

    timed_loops = []
    real_time_loop = gt.time_loop

    def counting_time_loop(solver, state, dt, seconds, **kw):
        before, t0 = solver.steps_taken, time.perf_counter()
        res = real_time_loop(solver, state, dt, seconds, **kw)
        timed_loops.append({"solver": solver, "state": state, "wall": time.perf_counter() - t0,
                            "steps_taken": solver.steps_taken - before})
        return res

    monkeypatch.setattr(gt, "time_loop", counting_time_loop)
    out = tmp_path / "r.json"
    md = tmp_path / "r.md"
    rows = gt.main(["--device", device, "--sizes", "1500", "--cases", "lj,organ,springs", "--seconds", "0.05",
                    "--no-energy", "--out", str(out), "--markdown", str(md)])
    doc = json.loads(out.read_text())
    assert doc["machine"]["warp_version"] == wp.__version__
    bw = doc["copy_bandwidth"]["copy_bandwidth_Bps"]
    assert bw > 1e8  # any machine copies > 100 MB/s
    timed = [r for r in doc["rows"] if "skipped" not in r]
    assert {r["case"] for r in timed} == {"lj", "organ", "springs"}
    assert len(timed) == len(timed_loops)  # one timed loop per row, in order
    for r, loop in zip(timed, timed_loops):
        n = loop["state"].count
        assert r["N"] == n == 1500 and r["dt_s"] > 0
        # the time loop ran 2 plain steps, the capture run and the chunk timing, then the timed steps
        assert loop["steps_taken"] == r["steps"] + 2 + 2 * r["capture_chunk"]
        assert 0 < r["seconds"] <= loop["wall"]
        assert r["PS_per_s"] >= n * r["steps"] / loop["wall"]
        assert 100 < r["bytes_per_particle_step"] < 2000
        if r["case"] in ("lj", "organ"):
            g = loop["solver"].grid_for(loop["state"])
            assert r["grid_cells"] == int(np.prod(g.dims))
        if r.get("neighbor_list"):
            # the harness's mean list length (host count at the final positions) against the
            # engine's own list (built at the last rebuild, at most skin / 2 away): within 5 %
            g = loop["solver"].grid_for(loop["state"])
            entries = int(g.nnb.numpy()[:n].sum()) * (2 if g.half else 1)
            assert r["list_length"] == pytest.approx(entries / n, rel=0.05), (
                r["variant"], r["list_length"], entries / n)
    springs = [r for r in timed if r["case"] == "springs"][0]
    # 12 fcc nearest neighbours (fewer at the surface), counted here with a cKDTree
    x = gt.fcc_cluster(1500, 2.0 * gt.R_SPRING * math.sqrt(2.0))
    n_pairs = len(cKDTree(x).query_pairs(1.2 * 2.0 * gt.R_SPRING))
    assert springs["springs"] == n_pairs
    assert springs["springs_per_particle"] == pytest.approx(2.0 * n_pairs / 1500, rel=1e-12)
    lj = [r for r in timed if r["case"] == "lj"]
    assert all(r["cutoff_sigma"] == 2.5 and r["density_sigma3"] == 0.8442 for r in lj)
    text = md.read_text()
    assert "copy bandwidth" in text and "| lj |" in text and "| springs |" in text
    assert len(rows) == len(doc["rows"])


def test_inlj_list_width_and_visited_pairs():
    """The README's Verlet-list figures at in.lj density (4,000 particles, CPU, 20 steps, issue 21):
    96 slots per particle in the full list (80 in the CPU's half list), and the list holds 1.44x
    the pairs inside the cutoff (list cutoff + skin), where a 27-cell query of the grid-every-step
    path (cells one cutoff wide) visits 27 / (4 pi / 3) = 6.4x."""
    widths = {}
    for half in (False, True):
        st, solver, dt, _ = gt.setup_lj(4000, "cpu", {"neighbor_half": half})
        solver.simulate(st, dt, 20)
        g = solver.grid_for(st)
        widths[half] = int(g.max_nb)
    assert widths == {False: 96, True: 80}
    nb = gt.mean_neighbours(st.positions_numpy(), st.radii_numpy(), gt.LJ_CUTOFF, extra=g.skin)
    assert nb["list_interior"] / nb["interior"] == pytest.approx(1.44, abs=0.02)
    st2, plain, _, _ = gt.setup_lj(4000, "cpu", {"neighbor_list": False})
    plain.compute_forces(st2)
    cell = plain.grid_for(st2).cell
    rc = gt.LJ_CUTOFF * 2.0 * gt.R_LJ
    assert 27 * cell ** 3 / (4.0 / 3.0 * math.pi * rc ** 3) == pytest.approx(6.45, abs=0.01)


def test_byte_model_and_fill_radius():
    # plain hash grid: 164 B of state traffic + 88 B grid build + 8 B per cell
    assert gt.bytes_pair_step(1000, 500, False) == pytest.approx(252 * 1000 + 8 * 500)
    # Verlet list: the same grid build (every step), check 32 + cell-ordered copy 36 + count 4,
    # and 4 B per listed neighbour
    assert gt.bytes_pair_step(1000, 500, True, 80.0) == pytest.approx((252 + 72 + 320) * 1000 + 8 * 500)
    assert gt.bytes_spring_step(10, 12) == pytest.approx(10 * (16 + 60 + 240 + 84))
    # 1e6 spheres at volume fraction 0.55 of 2e5 mm^3
    r = gt.mono_radius_for(2.0e5, 1.0e6)
    assert 1.0e6 * 4 / 3 * np.pi * r ** 3 == pytest.approx(0.55 * 2.0e5)


def test_harness_lanes_side_by_side():
    """--lanes L...: one list row per lane count (the variant label says which), same N."""
    rows = gt.main(["--device", "cpu", "--sizes", "1000", "--cases", "lj", "--seconds", "0.05", "--variants", "on",
                    "--lanes", "1", "4", "--no-energy"])
    timed = [r for r in rows if "skipped" not in r]
    assert [r["variant"] for r in timed] == ["neighbor_list=True", "neighbor_list=True,list_lanes=4"]
    assert all(r["N"] == 1000 and r["PS_per_s"] > 0 for r in timed)


def test_harness_sweep_side_by_side():
    """--sweep KEY=V1,V2: one list row per value (labelled), the product over repeated sweeps."""
    rows = gt.main(["--device", "cpu", "--sizes", "1000", "--cases", "lj", "--seconds", "0.05", "--variants", "on",
                    "--sweep", "list_unroll=1,4", "--sweep", "neighbor_half=False", "--no-energy"])
    timed = [r for r in rows if "skipped" not in r]
    assert [r["variant"] for r in timed] == ["neighbor_list=True,list_unroll=1,neighbor_half=False",
                                             "neighbor_list=True,list_unroll=4,neighbor_half=False"]
    assert all(r["N"] == 1000 and r["PS_per_s"] > 0 for r in timed)


def test_swept_capture_chunk_is_the_timed_graph_size():
    """--sweep capture_chunk=N: the timed loop launches graphs of N steps (not its own ~0.25 s
    choice), so the row's steps are whole multiples of N and each row reports its own N."""
    rows = gt.main(["--device", "cpu", "--sizes", "800", "--cases", "lj,organ", "--seconds", "0.05",
                    "--variants", "on", "--sweep", "capture_chunk=3,7", "--no-energy"])
    timed = [r for r in rows if "skipped" not in r]
    assert sorted((r["case"], r["capture_chunk"]) for r in timed) == [("lj", 3), ("lj", 7), ("organ", 3),
                                                                       ("organ", 7)]
    for r in timed:
        assert r["steps"] % r["capture_chunk"] == 0 and r["steps"] > 0
        assert r["variant"].endswith(f"capture_chunk={r['capture_chunk']}")


def test_timed_graphs_run_about_graph_s_each():
    """Without a chunk the timed loop sizes its graphs to ~``graph_s`` of steps (one plain step
    timed first), within 2 .. ``max_chunk``; the timed steps are whole graphs."""
    from warp_organs.engine import LennardJones, ParticleState, Solver
    from warp_organs.studies.throughput_measure import time_loop

    rng = np.random.default_rng(2)
    k = 6
    x = np.stack(np.meshgrid(*[np.arange(k) * 1.1] * 3, indexing="ij"), -1).reshape(-1, 3)
    st = ParticleState(k ** 3, device="cpu")
    st.add(x + rng.uniform(-0.05, 0.05, size=x.shape), np.full(len(x), 0.5))
    s = Solver([LennardJones(epsilon=0.01)], device="cpu")
    long = time_loop(s, st, 1e-3, 0.01, max_chunk=9, graph_s=100.0)
    short = time_loop(s, st, 1e-3, 0.01, graph_s=1e-9)
    assert long["capture_chunk"] == 9 and short["capture_chunk"] == 2
    for r in (long, short):
        assert r["steps"] % r["capture_chunk"] == 0 and r["ms_per_step"] > 0


def test_sweep_drops_options_a_variant_does_not_use():
    """A hash-grid row swept over the own cell grid's cell_order runs once, without it; the own
    grid keeps one row per cell order."""
    import argparse

    from warp_organs.studies.throughput import _variants

    a = argparse.Namespace(variants="on", solver_option=[], lanes=None,
                           sweep=["neighbor_grid=hash,cells", "cell_order=rows,morton", "sort_every=0,64"])
    labels = [label for label, _ in _variants(a)]
    assert labels == ["neighbor_list=True,neighbor_grid=hash,sort_every=0",
                      "neighbor_list=True,neighbor_grid=hash,sort_every=64",
                      "neighbor_list=True,neighbor_grid=cells,cell_order=rows,sort_every=0",
                      "neighbor_list=True,neighbor_grid=cells,cell_order=rows,sort_every=64",
                      "neighbor_list=True,neighbor_grid=cells,cell_order=morton,sort_every=0",
                      "neighbor_list=True,neighbor_grid=cells,cell_order=morton,sort_every=64"]


def _report_header(name: str, device: str, bandwidth: float) -> tuple[dict, dict]:
    """The machine and copy-bandwidth records :func:`markdown` takes, for a report built by hand."""
    info = {"device_name": name, "device": device, "warp_version": wp.__version__, "numpy_version": np.__version__,
            "python_version": "3", "cpu_model": "x", "cpu_cores": 1, "load_average": "0", "date_utc": "now",
            "git": "abc"}
    return info, {"copy_bytes": 2e8, "copy_bandwidth_Bps": bandwidth}


def test_report_lists_skipped_rows_outside_the_step_table():
    """A skipped row (too little memory, past --cpu-budget) has no timings: the markdown report
    names it below the tables instead of failing on its missing columns."""
    info, bw = _report_header("CPU", "cpu", 1e10)
    timed = {"case": "lj", "variant": "hash grid", "N": 1000, "neighbours_interior": 54.0, "neighbours_all": 40.0,
             "ms_per_step": 1.5, "PS_per_s": 6.7e5, "achieved_Bps": 1e9, "fraction_of_copy_bw": 0.1,
             "bytes_per_particle_step": 200.0, "steps": 10, "dt_s": 0.005, "host_cpu_fraction": 1.0}
    skipped = {"case": "lj", "variant": "hash grid", "N": 100_000, "skipped": "estimated 300 s > --cpu-budget 120 s"}
    text = gt.markdown(info, bw, [timed, skipped], "cmd")
    table = [ln for ln in text.splitlines() if ln.startswith("| lj |")]
    assert table == [table[0]] and "| 1,000 |" in table[0]
    assert "- skipped: lj N = 100,000: estimated 300 s > --cpu-budget 120 s" in text


def test_report_shows_the_host_share_of_captured_graphs():
    """A CUDA row with the GPU time of its whole captured graphs gets a line in the graph table:
    wall 0.64 ms/step against 0.52 ms inside the graphs is an 18.8 % host share. On the CPU
    (no graph activity timing) the rows carry no such column and the table is left out."""
    info, bw = _report_header("GPU", "cuda:0", 1e12)
    row = {"case": "lj", "variant": "cells", "N": 1_000_000, "neighbours_interior": 55.0, "neighbours_all": 52.0,
           "ms_per_step": 0.64, "PS_per_s": 1.56e9, "achieved_Bps": 9.7e11, "fraction_of_copy_bw": 0.23,
           "bytes_per_particle_step": 619.0, "steps": 1498, "dt_s": 0.005, "host_cpu_fraction": 1.0,
           "capture_chunk": 14, "graph_gpu_ms_per_step": 0.52}
    text = gt.markdown(info, bw, [row], "cmd")
    assert "| lj | cells | 1,000,000 | 14 | 0.64 | 0.52 | 18.8 % |" in text
    plain = {k: v for k, v in row.items() if k != "graph_gpu_ms_per_step"}
    assert "Whole captured graphs" not in gt.markdown(info, bw, [plain], "cmd")
    st, solver, dt, _ = gt.setup_lj(500, "cpu", {})
    assert gt.graph_gpu_time(solver, st, dt) == {}
