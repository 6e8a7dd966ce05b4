"""A run's USD in Blender, headless (``bpy``, Blender as a Python module; the optional extra
``pip install 'warp-organs[blender]'``, bpy 5.0 on Python 3.11): what Blender's USD importer makes
of the stage (:func:`probe`) and a Cycles render of one frame (:func:`render`).

What bpy 5.0 imports from a stage of :mod:`warp_organs.output.usd`: each object's particles as one
``POINTCLOUD`` object with animated positions (a Mesh Sequence Cache modifier reads the time
samples; attributes ``position``, ``radius`` = widths / 2, ``displayColor``), each iso-surface as a
``MESH`` sequence, each obstacle as a mesh under its animated Xform, all under a ``World`` empty
scaled by ``metersPerUnit`` (0.001: Blender works in metres, so a world position is mm x 0.001).
The frame range is set from the stage's start / end time codes (frame k = time code k); Blender's
scene frame rate is left as it is (set ``scene.render.fps`` yourself).

Command line (what the tests and the docs' picture run, each in a fresh process)::

    python -m warp_organs.output.blender probe RUN.usdc OUT.npz [--frames 0 5]
    python -m warp_organs.output.blender render RUN.usdc OUT.png [--frame F] [--size W H] [--samples N]

bpy 5.0.1 pins NumPy below 2, so it usually lives in an environment of its own; this file then runs
as a plain script by that environment's Python (it needs only bpy and NumPy, not warp_organs)::

    BLENDER_ENV/bin/python path/to/warp_organs/output/blender.py probe RUN.usdc OUT.npz

Units: the USD's mm; Blender's m (x 0.001).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

try:  # inside the package
    from ..errors import WarpOrgansError
except ImportError:  # run as a script by a Blender environment's Python, where warp_organs is not installed

    class WarpOrgansError(RuntimeError):
        """Stands in for :class:`warp_organs.errors.WarpOrgansError` outside the package."""

__all__ = ["probe", "render", "main"]


def _bpy():
    try:
        import bpy
    except ImportError:
        raise WarpOrgansError("Blender output needs bpy (Blender as a Python module, Python 3.11): pip install "
                              "'warp-organs[blender]'") from None
    return bpy


def _import(usd_path):
    """A fresh empty Blender scene with the stage imported; returns (bpy, scene)."""
    bpy = _bpy()
    path = Path(usd_path)
    if not path.is_file():
        raise WarpOrgansError(f"{path}: no such USD file")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if "FINISHED" not in bpy.ops.wm.usd_import(filepath=str(path.resolve()), set_frame_range=True):
        raise WarpOrgansError(f"{path}: Blender's USD import failed")
    return bpy, bpy.context.scene


def _points(bpy, obj) -> tuple[np.ndarray, np.ndarray]:
    """(object-local positions (N, 3) float32, world matrix (4, 4)) of a point cloud or mesh at the
    current frame, evaluated (modifiers applied)."""
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    data = ev.data
    if obj.type == "POINTCLOUD":
        n = len(data.points)
        p = np.zeros(3 * n, np.float32)
        data.attributes["position"].data.foreach_get("vector", p)
    else:
        n = len(data.vertices)
        p = np.zeros(3 * n, np.float32)
        data.vertices.foreach_get("co", p)
    return p.reshape(-1, 3), np.array(ev.matrix_world, np.float64)


def probe(usd_path, frames=None) -> dict:
    """Import ``usd_path`` into a fresh Blender scene and report what came in.

    Returns
    -------
    dict with ``frame_start``, ``frame_end``, ``fps`` (the scene's), ``objects`` ({name: type})
    and, per point cloud or mesh ``name`` and frame ``f`` of ``frames`` (default: first and last),
    ``name@f`` = object-local positions (N, 3) float32 [mm] (evaluated) and ``name@f:world`` =
    its world matrix (4, 4) [Blender units per mm], ``name:radius`` = the point radii [mm].
    """
    bpy, sc = _import(usd_path)
    out = {"frame_start": int(sc.frame_start), "frame_end": int(sc.frame_end), "fps": float(sc.render.fps),
           "objects": {o.name: o.type for o in bpy.data.objects}}
    frames = [sc.frame_start, sc.frame_end] if frames is None else [int(f) for f in frames]
    for f in frames:
        sc.frame_set(f)
        for o in bpy.data.objects:
            if o.type in ("POINTCLOUD", "MESH"):
                p, m = _points(bpy, o)
                out[f"{o.name}@{f}"], out[f"{o.name}@{f}:world"] = p, m
                if o.type == "POINTCLOUD" and f"{o.name}:radius" not in out:
                    ev = o.evaluated_get(bpy.context.evaluated_depsgraph_get())
                    r = np.zeros(len(ev.data.points), np.float32)
                    ev.data.attributes["radius"].data.foreach_get("value", r)
                    out[f"{o.name}:radius"] = r
    return out


def _material(bpy, name, color=None, attribute=None, alpha=1.0):
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # Blender < 5 (5.0 makes node trees by default and deprecates use_nodes)
        mat.use_nodes = True
    nt = mat.node_tree
    bsdf = nt.nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = 0.45
    if attribute is not None:
        at = nt.nodes.new("ShaderNodeAttribute")
        at.attribute_name = attribute
        nt.links.new(at.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    if alpha < 1.0:
        bsdf.inputs["Alpha"].default_value = alpha
    return mat


def _cut_and_colour(bpy, obj, mat, axis: str, at: float):
    """Geometry nodes on a point cloud: delete the points with ``axis`` < ``at`` (object-local mm),
    then set the material (a cut-away that shows the layers inside)."""
    ng = bpy.data.node_groups.new("warp_organs_cut", "GeometryNodeTree")
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = ng.nodes, ng.links
    gi, go = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    pos, sep = nodes.new("GeometryNodeInputPosition"), nodes.new("ShaderNodeSeparateXYZ")
    cmp = nodes.new("FunctionNodeCompare")
    cmp.data_type, cmp.operation = "FLOAT", "LESS_THAN"
    cmp.inputs["B"].default_value = float(at)
    dl = nodes.new("GeometryNodeDeleteGeometry")
    dl.domain = "POINT"
    sm = nodes.new("GeometryNodeSetMaterial")
    sm.inputs["Material"].default_value = mat
    links.new(gi.outputs[0], dl.inputs["Geometry"])
    links.new(pos.outputs[0], sep.inputs[0])
    links.new(sep.outputs[axis.upper()], cmp.inputs["A"])
    links.new(cmp.outputs[0], dl.inputs["Selection"])
    links.new(dl.outputs[0], sm.inputs["Geometry"])
    links.new(sm.outputs[0], go.inputs[0])
    obj.modifiers.new("warp_organs_cut", "NODES").node_group = ng


def render(usd_path, png, *, frame: int | None = None, size=(640, 400), samples: int = 16, cut: str | None = "x",
           view=(-1.0, -0.35, 0.45), surface: bool = False) -> Path:
    """Render one frame of a run's USD with Cycles on the CPU (headless) to ``png``.

    The particles are coloured by layer (their ``displayColor``), cut away at the centre of the
    particles along ``cut`` (``"x"``, ``"y"``, ``"z"`` or None: the half below is removed, so the
    layers show), obstacles in blue; iso-surfaces are hidden unless ``surface``. The camera looks
    at the particles' centre from the direction ``view`` (world axes), framing them all. Returns
    the path (written by Blender; ``frame`` default: the last).
    """
    bpy, sc = _import(usd_path)
    import mathutils  # Blender's, with bpy

    sc.frame_set(sc.frame_end if frame is None else int(frame))
    clouds = [o for o in bpy.data.objects if o.type == "POINTCLOUD"]
    if not clouds:
        raise WarpOrgansError(f"{usd_path}: no particles (point clouds) came in")
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for o in clouds:
        p, m = _points(bpy, o)
        w = p.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        lo, hi = np.minimum(lo, w.min(0)), np.maximum(hi, w.max(0))
        if cut is not None:
            ax = "xyz".index(cut)
            _cut_and_colour(bpy, o, _material(bpy, f"{o.name}_layers", attribute="displayColor"), cut,
                            float(np.median(p[:, ax])))
        else:
            o.data.materials.append(_material(bpy, f"{o.name}_layers", attribute="displayColor"))
    blue = _material(bpy, "obstacle", color=(0.42, 0.52, 0.78))
    for o in bpy.data.objects:
        if o.type == "MESH":
            if o.name.endswith("_surface"):
                o.hide_render = not surface
                o.data.materials.append(_material(bpy, "surface", color=(0.9, 0.75, 0.65), alpha=0.35))
            elif o.name != "boundary":
                o.data.materials.append(blue)
            else:
                o.hide_render = True
    centre, ext = (lo + hi) / 2, float((hi - lo).max())
    cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    sc.collection.objects.link(cam)
    sc.camera = cam
    d = mathutils.Vector([float(x) for x in view]).normalized()
    cam.location = mathutils.Vector(centre.tolist()) + d * (2.1 * ext)
    cam.rotation_euler = (-d).to_track_quat("-Z", "Y").to_euler()  # camera looks along -Z, its Y up
    cam.data.lens = 45.0
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    sun.data.energy = 2.2
    sun.rotation_euler = (math.radians(40), math.radians(-30), math.radians(-60))
    sc.collection.objects.link(sun)
    world = bpy.data.worlds.new("world")
    sc.world = world
    if world.node_tree is None:
        world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.93, 0.93, 0.95, 1.0)
    bg.inputs["Strength"].default_value = 0.8
    sc.view_settings.view_transform = "Standard"  # displayColor as it is (linear, USD's convention)
    r = sc.render
    r.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = int(samples)
    sc.cycles.use_denoising = int(samples) > 4
    r.resolution_x, r.resolution_y = int(size[0]), int(size[1])
    r.resolution_percentage = 100
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGB"
    r.image_settings.compression = 100
    png = Path(png).resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    r.filepath = str(png)
    bpy.ops.render.render(write_still=True)
    if not png.is_file():
        raise WarpOrgansError(f"Blender did not write {png}")
    return png


def main(argv=None) -> int:
    """``python -m warp_organs.output.blender probe|render ...`` (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python -m warp_organs.output.blender")
    sub = ap.add_subparsers(dest="cmd", required=True)
    pp = sub.add_parser("probe", help="import a USD, save what came in (NPZ)")
    pp.add_argument("usd")
    pp.add_argument("out")
    pp.add_argument("--frames", type=int, nargs="*")
    rp = sub.add_parser("render", help="Cycles (CPU) render of one frame to a PNG")
    rp.add_argument("usd")
    rp.add_argument("png")
    rp.add_argument("--frame", type=int)
    rp.add_argument("--size", type=int, nargs=2, default=(640, 400))
    rp.add_argument("--samples", type=int, default=16)
    rp.add_argument("--cut", choices=("x", "y", "z", "none"), default="x")
    rp.add_argument("--surface", action="store_true")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "probe":
            res = probe(a.usd, a.frames)
            meta = {k: res.pop(k) for k in ("frame_start", "frame_end", "fps", "objects")}
            np.savez(a.out, meta=np.array(json.dumps(meta)), **res)
        else:
            render(a.usd, a.png, frame=a.frame, size=a.size, samples=a.samples,
                   cut=None if a.cut == "none" else a.cut, surface=a.surface)
    except WarpOrgansError as e:
        print(f"warp_organs.output.blender: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
