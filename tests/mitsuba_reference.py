"""An independent reference: a CENG795 scene of Lambertian meshes and spheres, object
lights (LightMesh) and point lights, rendered by Mitsuba 3's path tracer.

    python3 tests/mitsuba_reference.py SCENE.xml OUT.exr --width W --height H --spp N

The course's conventions, and how they are carried over:
- Materials must use a normalised BRDF (ModifiedPhong or ModifiedBlinnPhong with
  normalized="true") with no specular part: that is Lambert's kd/π, Mitsuba's `diffuse`
  with reflectance kd. (The course's default Blinn-Phong and its non-normalised BRDFs
  have no 1/π: a diffuse kd there is Mitsuba's reflectance π·kd, which no physical
  material has, so such scenes are refused here.)
- A LightMesh's Radiance is an `area` emitter's radiance, emitted on the side its
  winding faces, as in Tessera. A PointLight's Intensity is a `point` emitter's
  intensity (W/sr): irradiance I·cos/d² in both.
- MaxRecursionDepth m: Tessera lights the hits of the first m bounces and sees emitters
  at bounce m, paths of m + 1 segments; Mitsuba's `max_depth` counts segments, so it is
  m + 1. Russian roulette is off in Mitsuba (rr_depth beyond max_depth): it changes
  only noise.
- The camera: Position, Gaze (or a lookAt GazePoint), Up, FovY (vertical, degrees).
Anything else in the scene is refused by name, so the reference is never silently of
another scene.
"""

import argparse
import os
import sys
import tempfile
import xml.etree.ElementTree as ET

import mitsuba as mi


def floats(el):
    return [float(x) for x in el.text.split()]


def refuse(what):
    sys.exit(f"mitsuba_reference: {what} is not supported by this converter")


def write_ply(path, positions, faces):
    with open(path, "w") as f:
        f.write("ply\nformat ascii 1.0\n")
        f.write(f"element vertex {len(positions)}\nproperty float x\nproperty float y\nproperty float z\n")
        f.write(f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
        for p in positions:
            f.write(f"{p[0]} {p[1]} {p[2]}\n")
        for t in faces:
            f.write(f"3 {t[0]} {t[1]} {t[2]}\n")


def material(m, brdfs):
    """A material's Mitsuba BSDF, or the reason it has none."""
    mid = m.get("id")
    if m.get("type"):
        return f"material {mid} of type {m.get('type')}"
    def vec(name):
        return floats(m.find(name)) if m.find(name) is not None else [0.0, 0.0, 0.0]
    kd, ks = vec("DiffuseReflectance"), vec("SpecularReflectance")
    if vec("MirrorReflectance") != [0, 0, 0] or vec("Transparency") != [0, 0, 0]:
        return f"material {mid}'s mirror or glass"
    brdf = brdfs.get(m.get("BRDF"))
    lambert = brdf is not None and brdf.tag in ("ModifiedPhong", "ModifiedBlinnPhong") and brdf.get("normalized") == "true"
    if kd != [0, 0, 0] and not lambert:
        return f"material {mid} without a normalised BRDF (its diffuse has no 1/π)"
    if ks != [0, 0, 0]:
        return f"material {mid}'s specular part"
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": kd}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("out")
    ap.add_argument("--width", type=int, required=True)
    ap.add_argument("--height", type=int, required=True)
    ap.add_argument("--spp", type=int, required=True)
    ap.add_argument("--variant", default="scalar_rgb")
    args = ap.parse_args()
    mi.set_variant(args.variant)

    root = ET.parse(args.scene).getroot()
    v = floats(root.find("VertexData"))
    vertices = [v[i : i + 3] for i in range(0, len(v), 3)]
    zero_based = (root.findtext("ZeroBasedIndexing") or "false").strip() == "true"
    base = 0 if zero_based else 1
    brdfs = {}
    for section in root.findall("BRDFs"):
        for b in section:
            brdfs[b.get("id")] = b
    # Each material's Mitsuba BSDF, or why there is none (refused only when used).
    materials = {}
    for m in root.find("Materials"):
        materials[m.get("id")] = material(m, brdfs)

    def used(o):
        bsdf = materials[o.findtext("Material").strip()]
        if isinstance(bsdf, str):
            refuse(bsdf)
        return bsdf


    cams = root.find("Cameras")
    cam = cams[0]
    pos = floats(cam.find("Position"))
    up = floats(cam.find("Up"))
    if cam.find("Gaze") is not None:
        g = floats(cam.find("Gaze"))
        target = [pos[i] + g[i] for i in range(3)]
    else:
        target = floats(cam.find("GazePoint"))
    if cam.find("FovY") is None:
        refuse("a camera without FovY")
    max_depth = int(root.findtext("MaxRecursionDepth") or "6")

    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": max_depth + 1, "rr_depth": max_depth + 10},
        "sensor": {
            "type": "perspective",
            "fov": float(cam.findtext("FovY")),
            "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(origin=pos, target=target, up=up),
            "film": {
                "type": "hdrfilm",
                "width": args.width,
                "height": args.height,
                "rfilter": {"type": "box"},
                "pixel_format": "rgb",
            },
            "sampler": {"type": "independent", "sample_count": args.spp},
        },
    }
    tmp = tempfile.mkdtemp()
    for light in root.find("Lights"):
        if light.tag == "PointLight":
            scene[f"point{light.get('id')}"] = {
                "type": "point",
                "position": floats(light.find("Position")),
                "intensity": {"type": "rgb", "value": floats(light.find("Intensity"))},
            }
        elif light.tag == "AmbientLight":
            if floats(light) != [0, 0, 0]:
                refuse("an ambient light")
        else:
            refuse(light.tag)
    for o in root.find("Objects"):
        if o.find("Transformations") is not None or o.find("MotionBlur") is not None:
            refuse(f"{o.tag} {o.get('id')}'s transformations")
        if o.tag in ("Mesh", "LightMesh"):
            faces_el = o.find("Faces")
            offset = int(faces_el.get("vertexOffset", "0"))
            idx = [int(x) + offset - base for x in faces_el.text.split()]
            kept = sorted(set(idx))
            remap = {old: new for new, old in enumerate(kept)}
            ply = os.path.join(tmp, f"{o.tag}{o.get('id')}.ply")
            write_ply(ply, [vertices[i] for i in kept], [[remap[i] for i in idx[k : k + 3]] for k in range(0, len(idx), 3)])
            shape = {"type": "ply", "filename": ply, "face_normals": True}
            if o.tag == "LightMesh":
                shape["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": floats(o.find("Radiance"))}}
                shape["bsdf"] = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0, 0, 0]}}
                if used(o)["reflectance"]["value"] != [0, 0, 0]:
                    refuse("a light mesh that also reflects")
            else:
                shape["bsdf"] = used(o)
            scene[f"{o.tag}{o.get('id')}"] = shape
        elif o.tag == "Sphere":
            c = vertices[int(o.findtext("Center")) - base]
            scene[f"sphere{o.get('id')}"] = {
                "type": "sphere",
                "center": c,
                "radius": float(o.findtext("Radius")),
                "bsdf": used(o),
            }
        else:
            refuse(o.tag)
    image = mi.render(mi.load_dict(scene))
    mi.util.write_bitmap(args.out, image)


if __name__ == "__main__":
    main()
