<?xml version="1.0" encoding="utf-8"?><testsuites name="pytest tests"><testsuite name="pytest" errors="0" failures="3" skipped="0" tests="23" time="115.221" timestamp="2026-12-24T00:44:25.381506+00:00" hostname="vm"><testcase classname="tests.test_cuda_scenes" name="test_bundled_scene_cuda_equals_cpu[bladder]" time="35.264" /><testcase classname="tests.test_cuda_scenes" name="test_bundled_scene_cuda_equals_cpu[bladder_lj]" time="12.192" /><testcase classname="tests.test_cuda_scenes" name="test_bundled_scene_cuda_equals_cpu[fig11_two_cavities_decreasing]" time="3.593" /><testcase classname="tests.test_cuda_scenes" name="test_bundled_scene_cuda_equals_cpu[fig12_two_cavities_adaptive]" time="3.161" /><testcase classname="tests.test_cuda_scenes" name="test_bundled_scene_cuda_equals_cpu[fig6_mono_layer]" time="3.211" /><testcase classname="tests.test_cuda_scenes" name="test_bundled_scene_cuda_equals_cpu[fig7_multi_layer]" time="2.797" /><testcase classname="tests.test_cuda_scenes" name="test_bundled_scene_cuda_equals_cpu[fig9_square]" time="0.520" /><testcase classname="tests.test_cuda_scenes" name="test_bundled_scene_cuda_equals_cpu[fracture]" time="0.552"><failure message="ValueError: Hash grid cell width must be positive, got 0.0">name = 'fracture'

    @pytest.mark.parametrize("name", BUNDLED)
    def test_bundled_scene_cuda_equals_cpu(name):
        from warp_organs.scene import SCENES_DIR
    
        path = SCENES_DIR / f"{name}.toml"
        if name not in CHAOTIC:
&gt;           _compare(_short(path), name)

tests/test_cuda_scenes.py:104: 
_ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ 
tests/test_cuda_scenes.py:83: in _compare
    x_gpu, r_gpu, s_gpu = _frames(scene, "cuda:0", objects)
                          ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^
tests/test_cuda_scenes.py:75: in _frames
    res = sim.run(cfg.time.duration, cfg.time.fps, on_frame=rec, min_substeps=cfg.time.substeps,
/tmp/proj/warp_organs/deform/simulation.py:703: in run
    self.step_frame(copy)
/tmp/proj/warp_organs/deform/simulation.py:507: in step_frame
    self.solver.rebind_grid(self.state)  # CUDA hash grid: NeighborGrid.rebind says why
    ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^
/tmp/proj/warp_organs/engine/solver.py:283: in rebind_grid
    g.rebind(state)
/tmp/proj/warp_organs/engine/grid.py:322: in rebind
    self.grid.build(state.positions[: state.count], self.cell)
_ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ 

self = &lt;warp._src.types.HashGrid object at 0x7f4360359700&gt;
points = &lt;[AttributeError("'array' object has no attribute 'typecode'") raised in repr()] array object at 0x7f43602cb5c0&gt;
radius = 0.0, groups = None

    def build(self, points, radius, groups=None):
        """Update the hash grid data structure.
    
        This method rebuilds the underlying datastructure and should be called any time the set
        of points changes.
    
        Args:
            points (:class:`warp.array`): Array of points matching the grid's dtype
                (vec3h for float16, vec3/vec3f for float32, vec3d for float64)
            radius (float): The cell size to use for bucketing points, cells are cubes with edges of this width.
                            For best performance the radius used to construct the grid should match closely to
                            the radius used when performing queries.
            groups: Optional array of point group indices of data type :class:`warp.int32`.
                When provided, the grid is partitioned by group so grouped queries only visit points with the
                requested group id. This is intended for independent environments or worlds whose particles should not
                interact, even when their coordinates overlap. Omitting the group argument in
                :func:`warp.hash_grid_query` preserves the all-points traversal behavior.
                Group ids may be arbitrary ``int32`` values and are consumed on-device, so group assignments may
                change between rebuilds, including during CPU and CUDA graph replay.
    
        Raises:
            NotImplementedError: If called during a saveable graph capture
                (``apic=True``), because HashGrid serialization is not yet
                supported.
        """
        if not types_equal(points.dtype, self._vec_type):
            raise TypeError(f"Hash grid points should have type {self._vec_type.__name__}, got {points.dtype}")
        if radius &lt;= 0.0:
&gt;           raise ValueError(f"Hash grid cell width must be positive, got {radius}")
E           ValueError: Hash grid cell width must be positive, got 0.0

/tmp/site/warp/_src/types.py:8343: ValueError</failure></testcase><testcase classname="tests.test_cuda_scenes" name="test_bundled_scene_cuda_equals_cpu[oriented_body]" time="9.736" /><testcase classname="tests.test_cuda_scenes" name="test_bundled_scene_cuda_equals_cpu[respiration]" time="1.616" /><testcase classname="tests.test_cuda_scenes" name="test_patient_scene_cuda_equals_cpu" time="8.216" /><testcase classname="tests.test_cuda_scenes" name="test_cuda_overlap_and_sort_change_nothing_but_rounding" time="1.866" /><testcase classname="tests.test_cuda_scenes" name="test_cuda_state_accessors_in_user_order" time="0.005" /><testcase classname="tests.test_cuda_scenes" name="test_cuda_iso_surface_matches_cpu" time="2.915" /><testcase classname="tests.test_cuda_scenes" name="test_cuda_foreign_hash_grid_between_frames_changes_nothing" time="1.533" /><testcase classname="tests.test_cuda_scenes" name="test_cuda_bladder_with_iso_surfaces_runs_as_without" time="10.814" /><testcase classname="tests.test_engine" name="test_cpu_and_cuda_agree" time="1.375" /><testcase classname="tests.test_engine" name="test_cpu_and_cuda_agree_with_a_fill_springs_and_wall_contact" time="0.480"><failure message="ValueError: Hash grid cell width must be positive, got 0.0">@pytest.mark.skipif(not HAS_CUDA, reason="needs CUDA")
    def test_cpu_and_cuda_agree_with_a_fill_springs_and_wall_contact():
        """CPU vs CUDA on what a scene does: a layered fill of a 10 mm sphere on each device (same
        seed), then the CPU fill linked by springs and dropped onto a wall on both devices (contact
        every step, flags compared). Measured (H200, Warp 1.19, 2026-12-23): the fills are not
        identical (96 vs 97 particles: a birth decided by float round-off near a threshold), both
        valid; after 400 steps (712 substeps, 95 particles in contact) positions differ by 2.9e-4 mm,
        velocities by 0.011 mm/s, flags equal."""
        from warp_organs.filling import FillConfig, fill
    
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
        cfg = FillConfig(radius_max=3.0, radius_min=1.5, seed=4, metric_samples=2000, interior_samples=2000)
        bc = fill(Boundary.from_mesh(sphere, device="cpu"), cfg, device="cpu")
        bg = fill(Boundary.from_mesh(sphere, device="cuda"), cfg, device="cuda")
        for b in (bc, bg):
            assert b.report.escaped == 0 and b.report.protruding == 0 and b.report.max_overlap &lt;= 0.05
        assert abs(len(bc.radii) - len(bg.radii)) &lt;= 2, (len(bc.radii), len(bg.radii))
&gt;       (xc, vc, fc, nc), (xg, vg, fg, ng) = _wall_springs_run("cpu", bc), _wall_springs_run("cuda", bc)
                                                                           ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^

tests/test_engine.py:516: 
_ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ 
tests/test_engine.py:494: in _wall_springs_run
    sim.step_frame()
/tmp/proj/warp_organs/deform/simulation.py:507: in step_frame
    self.solver.rebind_grid(self.state)  # CUDA hash grid: NeighborGrid.rebind says why
    ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^
/tmp/proj/warp_organs/engine/solver.py:283: in rebind_grid
    g.rebind(state)
/tmp/proj/warp_organs/engine/grid.py:322: in rebind
    self.grid.build(state.positions[: state.count], self.cell)
_ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ 

self = &lt;warp._src.types.HashGrid object at 0x7f4360435b80&gt;
points = &lt;[AttributeError("'array' object has no attribute 'typecode'") raised in repr()] array object at 0x7f4356a9c590&gt;
radius = 0.0, groups = None

    def build(self, points, radius, groups=None):
        """Update the hash grid data structure.
    
        This method rebuilds the underlying datastructure and should be called any time the set
        of points changes.
    
        Args:
            points (:class:`warp.array`): Array of points matching the grid's dtype
                (vec3h for float16, vec3/vec3f for float32, vec3d for float64)
            radius (float): The cell size to use for bucketing points, cells are cubes with edges of this width.
                            For best performance the radius used to construct the grid should match closely to
                            the radius used when performing queries.
            groups: Optional array of point group indices of data type :class:`warp.int32`.
                When provided, the grid is partitioned by group so grouped queries only visit points with the
                requested group id. This is intended for independent environments or worlds whose particles should not
                interact, even when their coordinates overlap. Omitting the group argument in
                :func:`warp.hash_grid_query` preserves the all-points traversal behavior.
                Group ids may be arbitrary ``int32`` values and are consumed on-device, so group assignments may
                change between rebuilds, including during CPU and CUDA graph replay.
    
        Raises:
            NotImplementedError: If called during a saveable graph capture
                (``apic=True``), because HashGrid serialization is not yet
                supported.
        """
        if not types_equal(points.dtype, self._vec_type):
            raise TypeError(f"Hash grid points should have type {self._vec_type.__name__}, got {points.dtype}")
        if radius &lt;= 0.0:
&gt;           raise ValueError(f"Hash grid cell width must be positive, got {radius}")
E           ValueError: Hash grid cell width must be positive, got 0.0

/tmp/site/warp/_src/types.py:8343: ValueError</failure></testcase><testcase classname="tests.test_verlet" name="test_fused_cuda_step_agrees_with_cpu" time="0.247" /><testcase classname="tests.test_verlet" name="test_own_cell_grid_equals_hash_grid[cuda]" time="0.292" /><testcase classname="tests.test_verlet" name="test_morton_cells_and_narrow_cells_list_the_same_pairs[cuda]" time="0.389" /><testcase classname="tests.test_verlet" name="test_list_block_dim_changes_no_result[cuda]" time="8.706"><failure message="RuntimeError: Error launching kernel: nlist_build_kernel on device cuda:0: Warp CUDA error 701: too many resources requested for launch (in function wp_cuda_launch_kernel, /builds/omniverse/warp/warp/native/warp.cu:5931)">device = 'cuda'

    def test_list_block_dim_changes_no_result(device):
        """``Solver(list_block_dim=)`` sets the CUDA block size of the list build and list force
        kernels: the same lists and forces bit for bit (a gather, each thread writes its own row);
        anything but a power of two from 32 to 1024 is refused."""
        import pytest
    
        from warp_organs.errors import WarpOrgansError
    
        lj = LennardJones(epsilon=0.05)
        out = []
        for bd in (64, 256, 1024):
            st = _gas(device, n=900, seed=5)
            s = Solver([lj], device=device, neighbor_grid="cells", neighbor_half=False, list_block_dim=bd)
&gt;           f = _forces(s, st)
                ^^^^^^^^^^^^^^

tests/test_verlet.py:723: 
_ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ 
tests/test_verlet.py:37: in _forces
    return solver.compute_forces(st).numpy()[: st.count].astype(np.float64).copy()
           ^^^^^^^^^^^^^^^^^^^^^^^^^
/tmp/proj/warp_organs/engine/solver.py:462: in compute_forces
    grid.update(state, factor)
/tmp/proj/warp_organs/engine/grid.py:295: in update
    if self.ready(state, factor):
       ^^^^^^^^^^^^^^^^^^^^^^^^^
/tmp/proj/warp_organs/engine/grid.py:282: in ready
    self._prepare(state, factor, key)
/tmp/proj/warp_organs/engine/grid.py:507: in _prepare
    self._build_now(state)
/tmp/proj/warp_organs/engine/grid.py:490: in _build_now
    self._rebuild(state)
/tmp/proj/warp_organs/engine/grid.py:367: in _rebuild
    wp.capture_if(self.flag, on_true=self._rebuild_cells, state=state)
/tmp/site/warp/_src/context.py:13987: in capture_if
    on_true(**kwargs)
/tmp/proj/warp_organs/engine/grid.py:481: in _rebuild_cells
    self._build_list(state)
/tmp/proj/warp_organs/engine/grid.py:444: in _build_list
    wp.launch(nlist_build_kernel, dim=state.count,
/tmp/site/warp/_src/context.py:12337: in launch
    _raise_cuda_launch_error(kernel, device, hooks, False)
_ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ _ 

kernel = &lt;warp._src.context.Kernel object at 0x7f43615d1a00&gt;, device = 'cuda:0'
hooks = &lt;warp._src.context.KernelHooks object at 0x7f43600ab170&gt;
adjoint = False

    def _raise_cuda_launch_error(kernel: Kernel, device: Device, hooks: KernelHooks, adjoint: bool) -&gt; None:
        """Raise a RuntimeError describing a failed CUDA kernel launch.
    
        Call only on the failure path (``if wp_cuda_launch_kernel(...):``) so the
        success path -- the overwhelming majority of launches -- never enters this
        function. The seven call sites must keep the launch+raise inlined and in sync.
    
        A kernel whose dynamic shared memory could not be configured fails every launch, since
        the same byte count goes to ``cuLaunchKernel``. The load-time warning fires only once
        because hooks are cached, so this is the only diagnostic from the second launch onward.
        """
        direction = "backward" if adjoint else "forward"
        shortfall = hooks.backward_smem_shortfall if adjoint else hooks.forward_smem_shortfall
        if shortfall is not None:
            raise RuntimeError(
                f"Error launching kernel: {kernel.key} on device {device}: the {direction} kernel requests "
                f"{hooks.backward_smem_bytes if adjoint else hooks.forward_smem_bytes} bytes of dynamic shared "
                f"memory, {shortfall}. {_SMEM_MITIGATION_MSG}"
            )
    
        err = runtime.get_error_string()
&gt;       raise RuntimeError(f"Error launching kernel: {kernel.key} on device {device}: {err}")
E       RuntimeError: Error launching kernel: nlist_build_kernel on device cuda:0: Warp CUDA error 701: too many resources requested for launch (in function wp_cuda_launch_kernel, /builds/omniverse/warp/warp/native/warp.cu:5931)

/tmp/site/warp/_src/context.py:11346: RuntimeError</failure></testcase><testcase classname="tests.test_verlet" name="test_chained_fused_steps_equal_single_steps[cuda]" time="0.094" /></testsuite></testsuites>