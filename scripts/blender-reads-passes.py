"""Blender's image loader against a Tessera EXR with render passes.

Run with Blender as a Python module (Python 3.11: `pip install "bpy==4.5.*" OpenEXR`):

    python scripts/blender-reads-passes.py STEM.exr

It loads the EXR as Blender does (`bpy.data.images.load`), lists the passes its
compositor's Image node offers, and sends each one (the beauty as `Combined`, then
albedo, normal, depth, spp, those the file has) through the compositor to a 32-bit EXR;
every value Blender wrote must equal the one OpenEXR's own reader reads from the file.
Exit status 1 names a pass Blender does not offer or reads otherwise.
"""

import os
import sys
import tempfile

import bpy
import numpy as np
import OpenEXR

PASSES = {"Combined": ["R", "G", "B"], "albedo": ["albedo.R", "albedo.G", "albedo.B"],
          "normal": ["normal.X", "normal.Y", "normal.Z"], "depth": ["depth.Z"], "spp": ["spp.V"]}


def planes(path):
    """Every channel of the file as a float plane, by its full name (OpenEXR groups
    `layer.R/G/B` into one array named `layer`, and R, G, B into `RGB`)."""
    out = {}
    for name, ch in OpenEXR.File(path).channels().items():
        px = ch.pixels
        if px.ndim == 3:
            prefix = "" if name in ("RGB", "RGBA") else name + "."
            for i, c in enumerate("RGBA"[: px.shape[2]]):
                out[prefix + c] = px[..., i]
        else:
            out[name] = px
    return out


def main(path):
    src = planes(path)
    img = bpy.data.images.load(os.path.abspath(path))
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    h, w = next(iter(src.values())).shape
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = w, h, 100
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.view_settings.view_transform = "Standard"
    scene.use_nodes = True
    tree = scene.node_tree
    for n in list(tree.nodes):
        tree.nodes.remove(n)
    node = tree.nodes.new("CompositorNodeImage")
    node.image = img
    offered = [o.name for o in node.outputs]
    print(f"{path}: Blender reads it as {img.type}, passes {offered}")
    comp = tree.nodes.new("CompositorNodeComposite")
    failed = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, channels in PASSES.items():
            if not all(c in src for c in channels):
                continue
            if name not in offered:
                failed.append(f"{name}: not offered")
                continue
            tree.links.new(node.outputs[name], comp.inputs["Image"])
            scene.render.filepath = os.path.join(tmp, name + ".exr")
            bpy.ops.render.render(write_still=True)
            got = planes(scene.render.filepath)
            diff = max(float(np.abs(got["RGB"[i]] - src[c]).max()) for i, c in enumerate(channels))
            print(f"  {name}: {len(channels)} channels, largest difference {diff}")
            if diff != 0.0:
                failed.append(f"{name}: differs by {diff}")
    if failed:
        print("FAILED: " + "; ".join(failed))
        sys.exit(1)
    print("every pass reads as OpenEXR reads it")


if __name__ == "__main__":
    main(sys.argv[-1])
