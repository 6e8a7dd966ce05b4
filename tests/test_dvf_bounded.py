"""Issue 20 item 4: a DVF that is bounded and folds nowhere.

The exported DVF must not invent motion (no voxel moves farther than the farthest particle) and
must not fold (``det J > 0`` for the map ``x -> x + u`` at every voxel, the standard DVF check);
a rigid motion is still reproduced where the particles are. The Jacobian is computed here
independently of :func:`warp_organs.output.dvf_checks.jacobian_determinant` (plain ``numpy.gradient``
on an axis-aligned grid), so the checks also run against the code before the fix.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from warp_organs import output as rt
from warp_organs.boundary import Boundary
from warp_organs.scene import SCENES_DIR, load_scene

RADII = (20.0, 15.0, 18.0)
"""Semi-axes [mm] of the synthetic organ (that of the respiration scene)."""


def _det_j(vectors, spacing) -> np.ndarray:
    """det(I + du/dx) per voxel of an axis-aligned grid (central differences, numpy.gradient)."""
    v = np.asarray(vectors, np.float64)
    J = np.zeros(v.shape[:3] + (3, 3))
    for a in range(3):
        J[..., :, a] = np.gradient(v, spacing[a], axis=a)
    return np.linalg.det(J + np.eye(3))


@pytest.fixture(scope="module")
def breathing():
    """One shortened breathing cycle of the respiration scene (CPU), as tests/test_radiotherapy.py
    records it (1 s, 10 frames per second, coarser tissue)."""
    sc = load_scene(SCENES_DIR / "respiration.toml",
                    overrides={"obstacles.1.motion.period": 1.0, "time.duration": 1.0, "time.fps": 10,
                               "time.settle": 0.2, "objects.2.lattice.radius": 5.0, "output.usd": None,
                               "output.metrics": None})
    _, traj = rt.record_trajectory(sc, device="cpu")
    return traj


@pytest.fixture(scope="module")
def phase_fields(breathing):
    """DVFs of every object at 4 phases on the default 3 mm grid, and the particle displacements."""
    traj = breathing
    out = []
    for f in rt.phase_frames(traj, 4):
        d = rt.displacement_field(traj, int(f), spacing=3.0, device="cpu")
        u = np.linalg.norm(traj.positions[f].astype(np.float64) - traj.rest_positions, axis=1)
        out.append((int(f), d, float(u.max())))
    return out


def test_respiration_dvf_never_exceeds_the_particles(phase_fields):
    """On the respiration scene no voxel of the DVF moves farther than the farthest particle
    (+1e-6 mm; float32 storage), at every phase; the organ alone on a 2 mm grid too (the issue's
    case: overshoot worst in the margin just outside the organ). Measured: 17.563 mm against
    17.571 mm at the last phase. Checked to fail before the fix (code 782220d: moving least
    squares extrapolated, from the first phase on: 1.4e-5 mm against 5.4e-6 mm at frame 0, 14.6 mm
    against 5.4 mm at frame 2, 42.6 mm against 17.6 mm at the last phase, on the 3 mm grid)."""
    assert max(pm for _, _, pm in phase_fields) > 12.0  # the diaphragm moves the particles 17.57 mm
    for f, d, pm in phase_fields:
        umax = float(np.linalg.norm(d.vectors.astype(np.float64), axis=-1).max())
        assert umax <= pm + 1e-6, (f, umax, pm)


def test_respiration_organ_dvf_bounded_2mm(breathing):
    """The organ alone (``--objects organ``) on the 2 mm grid: bounded by the organ particles'
    largest displacement (8.620 mm at the last frame) and no fold (min det J 0.528, bound 0.4).
    Checked to fail before the fix (max |u| 9.91 mm against 8.62 mm at the last frame, min det J
    -2.7)."""
    traj = breathing
    idx = traj.indices("organ")
    f = traj.n_frames - 1
    d = rt.displacement_field(traj, f, objects="organ", spacing=2.0, device="cpu")
    pm = float(np.linalg.norm(traj.positions[f, idx] - traj.rest_positions[idx], axis=1).max())
    assert pm > 6.0  # measured 8.62 mm
    assert np.linalg.norm(d.vectors.astype(np.float64), axis=-1).max() <= pm + 1e-6
    assert _det_j(d.vectors, d.grid.spacing).min() > 0.4  # measured 0.528


def test_respiration_dvf_folds_nowhere(phase_fields):
    """det J of x -> x + u is > 0 at every voxel of the grid (not only inside the mask), at every
    phase: above the fold repair's target 0.02 (measured 1.000, 0.476, 0.062, 0.024 at the 4
    phases); the module's own check agrees and reports the bound. Checked to fail before the fix
    (min det J -7.9, 2.9 % of the voxels folded, at the last phase)."""
    dets = [_det_j(d.vectors, d.grid.spacing) for _, d, _ in phase_fields]
    assert all(dj.min() > 0.02 for dj in dets), [(f, dj.min(), np.mean(dj <= 0))
                                              for (f, _, _), dj in zip(phase_fields, dets)]
    for (_, d, pm), dj in zip(phase_fields, dets):
        c = rt.dvf_checks(d)
        assert c["min_det_j"] == pytest.approx(dj.min(), abs=1e-9) and c["folded_fraction"] == 0.0
        assert c["max_particle_u"] == pytest.approx(pm, abs=1e-5) and c["max_u"] <= pm + 1e-6


def test_sharp_interfaces_fold(breathing):
    """The one tetrahedralisation of all objects is what keeps the field continuous across organ
    interfaces: with ``interfaces="sharp"`` (each organ's own particles) the jump at the
    interfaces folds. At the third of the 4 phases (frame 5), before the fold repair
    (``unfold=False``), the shared field folds nowhere (min det J 0.062) and the sharp one at 406
    voxels (min det J -0.99), exact on CPU; the repair then changes 4,205 voxels of the sharp field,
    none of the shared one."""
    traj = breathing
    f = int(rt.phase_frames(traj, 4)[2])
    assert f == 5
    shared = rt.displacement_field(traj, f, spacing=3.0, device="cpu")
    assert shared.repaired == 0  # so the field is the one before the repair
    c = rt.dvf_checks(shared)
    assert c["folded_voxels"] == 0 and c["min_det_j"] > 0.05  # measured 0.062
    sharp = rt.dvf_checks(rt.displacement_field(traj, f, spacing=3.0, interfaces="sharp", unfold=False, device="cpu"))
    assert sharp["folded_voxels"] == 406 and sharp["min_det_j"] < -0.75  # measured -0.991
    assert rt.displacement_field(traj, f, spacing=3.0, interfaces="sharp", device="cpu").repaired == 4205


def _organ(R=3.0, centre=(0.0, 8.0, 0.0)):
    """An ellipsoid surface and a cubic lattice of radius-R particles whose spheres lie inside it."""
    m = trimesh.creation.icosphere(subdivisions=3)
    m.vertices = m.vertices * np.array(RADII) + np.asarray(centre)
    ax = [np.arange(c - a, c + a + 1e-9, 2 * R) for c, a in zip(centre, RADII)]
    pts = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    pts = pts[-trimesh.proximity.signed_distance(m, pts) <= -R]
    return m, pts


def _rigid(rest, angle_deg=5.0, axis_point=(0.0, 8.0, 0.0), offset=(1.5, -2.0, 2.5)):
    """A rotation by angle_deg about the x axis through axis_point (inside the organ), then a
    translation: returns (moved rest, the motion as a function)."""
    a = np.radians(angle_deg)
    rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    c, t = np.asarray(axis_point), np.asarray(offset)

    def move(x):
        return (np.asarray(x, np.float64) - c) @ rot.T + c + t

    return move(rest), move


@pytest.mark.parametrize("angle", [5.0, 0.0])
def test_rigid_motion_reproduced_inside_the_organ(angle):
    """A rigid rotation by 5 degrees about an axis through the organ, plus a translation (and the
    translation alone), is reproduced to 0.01 mm at every voxel inside the organ that the particles
    span (their convex hull: beyond the last particle a convex combination cannot follow a
    rotation, which moves those points farther than any particle), the translation alone at every
    masked voxel; everywhere the field stays within the largest particle displacement, and it
    folds nowhere. Checked to fail before the fix (the rotation: moving least squares reproduced
    it, but by extrapolating: max |u| 4.93 mm against 4.41 mm for the particles, and min det J
    -1.4 at the mask; the translation: min det J -1.0 where the field stepped to zero there).
    Measured (CPU): 2,384 spanned voxels; the rotation reproduced to 4.6e-7 mm there (float32
    rounding, bound 7e-7), 0.585 mm at most over the masked voxels (the rotation of the gap
    beyond the last particle, bound 0.7), max |u| 4.4076 mm = the particles', min det J 0.362
    (bound 0.3); the translation exact (0 mm) at every masked voxel, min det J 0.271 (bound 0.22,
    in the falloff)."""
    from scipy.spatial import Delaunay

    m, p = _organ()
    moved, move = _rigid(p, angle)
    traj = rt.Trajectory([0.0, 0.1], [p, moved], p, 3.0, np.zeros(len(p)), None, ("organ",),
                         ((np.asarray(m.vertices), np.asarray(m.faces)),))
    d = rt.displacement_field(traj, 1, spacing=1.5, device="cpu")
    x = d.grid.centres()
    exact = move(x) - x
    err = np.linalg.norm(d.vectors.astype(np.float64) - exact, axis=-1)
    inside = Boundary.from_mesh(m, device="cpu").contains(x.reshape(-1, 3)).reshape(d.grid.shape)
    spanned = inside & (Delaunay(p).find_simplex(x.reshape(-1, 3)) >= 0).reshape(d.grid.shape)
    assert spanned.sum() == 2384
    assert err[spanned].max() < 7e-7
    if angle == 0.0:
        assert err[d.mask].max() == 0.0
    else:
        assert err[d.mask].max() < 0.7
    pm = float(np.linalg.norm(moved - p, axis=1).max())
    assert np.linalg.norm(d.vectors.astype(np.float64), axis=-1).max() <= pm + 1e-6
    assert _det_j(d.vectors, d.grid.spacing).min() > (0.3 if angle else 0.22)


def test_backward_field_inverse_consistent():
    """The backward field (phase -> reference, ``frame="rest", reference=1``) of a rigid motion is
    its inverse: ``|u(x) + u_b(x + u(x))|`` = 2.3e-7 mm (float32 rounding; bound 3.5e-7) at the
    1,151 masked voxels where both fields are inside the particles' hulls, mean 0.016 mm over the
    whole mask (bound 0.025), and :func:`dvf_checks` reports that error. Checked to fail before
    the fix (there was no backward field: no ``frame="rest"``, no ``falloff``; AttributeError)."""
    from scipy.spatial import Delaunay

    m, p = _organ()
    moved, move = _rigid(p, 5.0)
    traj = rt.Trajectory([0.0, 0.1], [p, moved], p, 3.0, np.zeros(len(p)), None, ("organ",),
                         ((np.asarray(m.vertices), np.asarray(m.faces)),))
    fw = rt.displacement_field(traj, 1, spacing=1.5, device="cpu")
    bw = rt.displacement_field(traj, "rest", fw.grid, reference=1, falloff=fw.falloff, device="cpu")
    assert bw.frame is None
    x = fw.grid.centres()[fw.mask]
    # inside the particles' hull, mapped to where the whole trilinear stencil of u_b (a voxel
    # around x + u) lies inside the moved particles' hull: there both fields are the exact motion
    ok = Delaunay(p).find_simplex(x) >= 0
    y = x + fw.vectors[fw.mask]
    tri = Delaunay(moved)
    for corner in np.array(np.meshgrid([-1.5, 1.5], [-1.5, 1.5], [-1.5, 1.5])).reshape(3, -1).T:
        ok &= tri.find_simplex(y + corner) >= 0
    e = rt.inverse_consistency(fw, bw)
    assert ok.sum() == 1151 and e[ok].max() < 3.5e-7
    c = rt.dvf_checks(fw, bw)
    assert c["inverse_consistency_max"] == pytest.approx(e.max()) and c["inverse_consistency_mean"] < 0.025


def test_export_reports_the_checks(breathing, tmp_path, capsys):
    """`warp-organs export --dvf --dvf-inverse` writes both fields per phase and prints, per
    phase, max |u| against the particles' largest displacement, the smallest det J, the folded
    fraction and the inverse-consistency error; export_result returns the same numbers. Checked
    to fail before the fix (no such argument, no such summary)."""
    path = tmp_path / "resp.trajectory.npz"
    rt.save_trajectory(breathing, path)
    rc = rt.export_cli([str(path), "--dvf", str(tmp_path / "d.mha"), "--dvf-inverse", str(tmp_path / "b.mha"),
                        "--phases", "2", "--objects", "organ", "--spacing", "3", "--device", "cpu"])
    assert rc == 0
    text = capsys.readouterr().out
    assert sorted(q.name for q in tmp_path.glob("*.mha")) == ["b_phase00.mha", "b_phase01.mha", "d_phase00.mha",
                                                              "d_phase01.mha"]
    lines = [ln for ln in text.splitlines() if "min det J" in ln]
    assert len(lines) == 2 and all("inverse consistency" in ln and "particles" in ln for ln in lines)
    res = rt.export_result(path, tmp_path / "e.nii.gz", phases=2, objects="organ", spacing=3.0, device="cpu")
    for c in res["dvf_checks"]:
        assert c["max_u"] <= c["max_particle_u"] + 1e-6 and c["min_det_j"] > 0 and c["folded_fraction"] == 0
    assert res["dvf_checks"][1]["max_particle_u"] > 6.0 and res["dvf_seconds"] > 0  # measured 8.62 mm


def test_export_refuses_outputs_over_inputs(breathing, tmp_path):
    """A backward DVF that would overwrite the forward one, or a one-phase DVF written over the
    reference grid image, is refused before any file is written. Checked to fail before the fix
    (there was no --dvf-inverse; --dvf over --grid replaced the CT image)."""
    import nibabel as nib

    from warp_organs.errors import WarpOrgansError

    path = tmp_path / "resp.trajectory.npz"
    rt.save_trajectory(breathing, path)
    ct = tmp_path / "ct.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.float32), np.diag([-3.0, -3.0, 3.0, 1.0])), str(ct))
    before = ct.read_bytes()
    with pytest.raises(WarpOrgansError, match="destroy the input"):
        rt.export_result(path, ct, phases=1, grid=ct, objects="organ", device="cpu")
    assert ct.read_bytes() == before
    with pytest.raises(WarpOrgansError, match="both write"):
        rt.export_result(path, tmp_path / "d.mha", phases=2, dvf_inverse=tmp_path / "d.mha", objects="organ",
                         spacing=3.0, device="cpu")
    assert not list(tmp_path.glob("d*.mha"))


def test_jacobian_check_flags_a_folded_field():
    """Negative control of the DVF checks (issue 21 item 5): ``u_x = -A sin(k x)`` along a voxel
    axis maps with ``det J = 1 - A k cos(k x)``, exactly known: A k = 1.5 folds wherever
    cos(k x) > 2/3 (a known fraction of the voxels), A k = 0.5 nowhere. The check must report the
    fold, its voxel count and fraction, on an oblique grid too; a uniform shift has det J = 1.
    Measured: central differences within 1.02e-3 A k of the exact det J (bound 1.5e-3 A k); 300
    folded inner voxels of 300 expected, 330 of the 1,200 with the one-sided faces (exact); A k =
    0.5: min det J 0.50051 (exact 0.5, bound 8e-4)."""
    from warp_organs.output import DisplacementField, VoxelGrid, dvf_checks, jacobian_determinant

    c, s_ = np.cos(0.3), np.sin(0.3)
    k = 2 * np.pi / 40.0  # one period over the 40 voxels (0.5 mm) of axis 0
    for direction in (np.eye(3), np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])):
        g = VoxelGrid((0.0, 0.0, 0.0), (0.5, 1.5, 2.0), (40, 6, 5), direction)
        ex = np.asarray(direction)[:, 0]
        x = np.tensordot(g.centres() - np.asarray(g.origin), ex, axes=([-1], [0]))
        for ak in (1.5, 0.5):
            u = (-(ak / k) * np.sin(k * x))[..., None] * ex
            f = DisplacementField(g, u.astype(np.float32), np.ones(g.shape, bool))
            dj = jacobian_determinant(f)
            exact = 1.0 - ak * np.cos(k * x)
            inner = slice(1, -1)  # central differences (the faces are one-sided)
            np.testing.assert_allclose(dj[inner], exact[inner], atol=1.5e-3 * ak, rtol=0)
            chk = dvf_checks(f)
            assert chk["min_det_j"] == pytest.approx(dj.min())
            want = np.count_nonzero(exact[inner] <= 0)
            got = np.count_nonzero(dj[inner] <= 0)
            if ak > 1:
                assert want == 300 and got == want and chk["folded_voxels"] == 330, (got, want, chk)
                assert chk["folded_fraction"] == pytest.approx(chk["folded_voxels"] / g.size)
            else:
                assert chk["folded_voxels"] == 0 and abs(chk["min_det_j"] - 0.5) < 8e-4, chk
        f = DisplacementField(g, np.broadcast_to(np.float32([3.0, -1.0, 2.0]), g.shape + (3,)).copy(),
                              np.ones(g.shape, bool))
        np.testing.assert_allclose(jacobian_determinant(f), 1.0, atol=1e-6)
