//! The numerical stability suite: the same scene far from the origin and at other
//! scales, rays along edges and grazing surfaces, dielectric corner cases, degenerate
//! input and long accumulations. Every image is checked for NaN and inf, and against the
//! image it should equal.

mod support;

use glam::Vec3;
use std::path::Path;

use tessera_tracer::compare::diff_ldr;
use tessera_tracer::image::LdrImage;
use tessera_tracer::output::ldr_image;
use tessera_tracer::{load_scene, render_image, HdrImage, SceneDesc, World};

/// Renders camera 0 of `desc` and returns the HDR image and its 8-bit output.
fn render(desc: &SceneDesc) -> (HdrImage, LdrImage) {
    let world = World::build(desc).unwrap_or_else(|e| panic!("{e}"));
    let (img, _) = render_image(&world, 0, |_, _| {});
    let cam = &desc.cameras[0];
    let ldr = ldr_image(&img, cam.tonemap.as_ref());
    (img, ldr)
}

fn non_finite(img: &HdrImage) -> usize {
    img.data.iter().filter(|v| !v.is_finite()).count()
}

/// A course scene at `scale` of its resolution.
fn course(rel: &str, scale: f32) -> Option<SceneDesc> {
    let root = support::course_scenes()?;
    let mut d = load_scene(&root.join(rel)).unwrap_or_else(|e| panic!("{e}"));
    for c in &mut d.cameras {
        c.width = (c.width as f32 * scale) as u32;
        c.height = (c.height as f32 * scale) as u32;
    }
    Some(d)
}

fn stem(rel: &str) -> &str {
    Path::new(rel).file_stem().and_then(|s| s.to_str()).unwrap_or(rel)
}

/// Keeps an image and its false-colour difference from the expected one for inspection.
fn keep(name: &str, image: &LdrImage, expected: &LdrImage) {
    let dir = support::out_dir("stability");
    image.write(&dir.join(format!("{name}.png"))).unwrap();
    expected.write(&dir.join(format!("{name}-expected.png"))).unwrap();
    tessera_tracer::compare::diff_picture(image, expected).write(&dir.join(format!("{name}-diff.png"))).unwrap();
}

const RELOCATED: [&str; 5] =
    ["hw1/two_spheres.xml", "hw1/simple.xml", "hw1/spheres.xml", "hw1/cornellbox.xml", "hw1/bunny.xml"];

/// Moving a scene far away rounds its own numbers (a camera at -0.02 + 1e4 is not
/// representable); the tracer is judged against the scene as it can be represented
/// there (moved out and back), and the rounding of the input is reported beside it.
#[test]
fn scenes_far_from_the_origin_render_the_same() {
    for rel in RELOCATED {
        let Some(desc) = course(rel, 0.5) else { return };
        let (_, base) = render(&desc);
        for offset in [1e4f32, 1e5, 1e6] {
            let moved = desc.relocated(Vec3::splat(offset), 1.0);
            let (hdr, ldr) = render(&moved);
            assert_eq!(non_finite(&hdr), 0, "{rel} moved by {offset:e}: NaN or inf pixels");
            let (_, representable) = render(&moved.relocated(Vec3::splat(-offset), 1.0));
            let d = diff_ldr(&ldr, &representable).unwrap();
            let input = diff_ldr(&representable, &base).unwrap();
            println!("{rel} moved by {offset:e} on every axis: {d}; the input's own rounding: {input}");
            keep(&format!("{}-moved-{offset:e}", stem(rel)), &ldr, &representable);
            assert!(d.mean_abs <= 0.5, "{rel} moved by {offset:e}: {d}");
        }
    }
}

/// Scaling by a power of two changes no bit of any number: the image must be the same
/// bit for bit. Decimal scales round every coordinate and are held to 0.5/255, except
/// where the scene has a singular configuration that rounding decides.
#[test]
fn scenes_scaled_up_and_down_render_the_same() {
    for rel in RELOCATED {
        let Some(desc) = course(rel, 0.5) else { return };
        let (base_hdr, base) = render(&desc);
        for scale in [1.0f32 / 1024.0, 1024.0] {
            let (hdr, _) = render(&desc.relocated(Vec3::ZERO, scale));
            let differ = hdr.data.iter().zip(&base_hdr.data).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
            assert_eq!(differ, 0, "{rel} scaled by {scale}: {differ} values changed");
        }
        for scale in [1e-3f32, 1e3] {
            let (hdr, ldr) = render(&desc.relocated(Vec3::ZERO, scale));
            assert_eq!(non_finite(&hdr), 0, "{rel} scaled by {scale:e}: NaN or inf pixels");
            let d = diff_ldr(&ldr, &base).unwrap();
            println!("{rel} scaled by {scale:e}: {d}");
            keep(&format!("{}-scale-{scale:e}", stem(rel)), &ldr, &base);
            assert!(d.mean_abs <= 0.5, "{rel} scaled by {scale:e}: {d}");
        }
    }
}

// ---------------------------------------------------------------------------------------
// Scenes written here: each isolates one hard case.

/// A scene file in a temporary folder (with any side files), loaded.
fn scene(xml: &str, files: &[(&str, &[u8])]) -> (tempfile::TempDir, SceneDesc) {
    let dir = tempfile::tempdir().unwrap();
    for (name, text) in files {
        std::fs::write(dir.path().join(name), text).unwrap();
    }
    let path = dir.path().join("scene.xml");
    std::fs::write(&path, xml).unwrap();
    let desc = load_scene(&path).unwrap_or_else(|e| panic!("{e}"));
    (dir, desc)
}

/// A camera at `pos` looking along `gaze` with a 90° square view, `res` pixels a side.
fn camera(pos: &str, gaze: &str, res: u32, samples: u32) -> String {
    format!(
        "<Cameras><Camera id=\"1\"><Position>{pos}</Position><Gaze>{gaze}</Gaze><Up>0 1 0</Up>
         <NearPlane>-1 1 -1 1</NearPlane><NearDistance>1</NearDistance><ImageResolution>{res} {res}</ImageResolution>
         <NumSamples>{samples}</NumSamples><ImageName>out.exr</ImageName></Camera></Cameras>"
    )
}

/// An icosphere: the icosahedron split `levels` times, on the unit sphere.
fn icosphere(levels: u32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let t = (1.0 + 5f32.sqrt()) / 2.0;
    let mut v: Vec<Vec3> = [
        (-1., t, 0.),
        (1., t, 0.),
        (-1., -t, 0.),
        (1., -t, 0.),
        (0., -1., t),
        (0., 1., t),
        (0., -1., -t),
        (0., 1., -t),
        (t, 0., -1.),
        (t, 0., 1.),
        (-t, 0., -1.),
        (-t, 0., 1.),
    ]
    .iter()
    .map(|&(x, y, z)| Vec3::new(x, y, z).normalize())
    .collect();
    let mut f: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..levels {
        let mut mid = std::collections::HashMap::new();
        let mut midpoint = |a: u32, b: u32, v: &mut Vec<Vec3>| {
            *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                v.push(((v[a as usize] + v[b as usize]) * 0.5).normalize());
                v.len() as u32 - 1
            })
        };
        f = f
            .iter()
            .flat_map(|&[a, b, c]| {
                let (ab, bc, ca) = (midpoint(a, b, &mut v), midpoint(b, c, &mut v), midpoint(c, a, &mut v));
                [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
            })
            .collect();
    }
    (v, f)
}

fn vertex_data(v: &[Vec3]) -> String {
    v.iter().map(|p| format!("{} {} {}\n", p.x, p.y, p.z)).collect()
}

fn faces(f: &[[u32; 3]]) -> String {
    f.iter().map(|t| format!("{} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1)).collect()
}

const PLAIN: &str = "<Materials><Material id=\"1\"><AmbientReflectance>1 1 1</AmbientReflectance>
    <DiffuseReflectance>0.5 0.5 0.5</DiffuseReflectance></Material></Materials>";

#[test]
fn rays_through_the_edges_and_vertices_of_a_closed_mesh_never_leak() {
    let (v, f) = icosphere(2);
    let xml = format!(
        "<Scene>{}<Lights><AmbientLight>1 1 1</AmbientLight></Lights>{PLAIN}
         <Transformations><Rotation id=\"1\">37 1 1 0</Rotation><Translation id=\"1\">10 0 0</Translation></Transformations>
         <VertexData>{}</VertexData><Objects><Mesh id=\"1\"><Material>1</Material><Faces>{}</Faces></Mesh>
         <MeshInstance id=\"2\" baseMeshId=\"1\"><Material>1</Material><Transformations>r1 t1</Transformations></MeshInstance>
         </Objects></Scene>",
        camera("0 0 10", "0 0 -1", 8, 1),
        vertex_data(&v),
        faces(&f)
    );
    let (_dir, desc) = scene(&xml, &[]);
    let world = World::build(&desc).unwrap();
    let to_world = world.frame.matrix();
    let placements = [glam::Mat4::IDENTITY, desc.instances[0].transform];
    // Every vertex and every edge's midpoint: the places where a test that is not
    // watertight lets rays through.
    let mut targets: Vec<Vec3> = v.clone();
    for t in &f {
        for k in 0..3 {
            targets.push((v[t[k] as usize] + v[t[(k + 1) % 3] as usize]) * 0.5);
        }
    }
    let mut rays = 0;
    for m in placements {
        let center = m.transform_point3(Vec3::ZERO);
        for &q in &targets {
            let target = m.transform_point3(q);
            let dir = (target - center).normalize();
            // From inside, and from outside towards the same point.
            for origin in [center, center + dir * 3.0] {
                let o = to_world.transform_point3(origin);
                let d = if origin == center { dir } else { -dir };
                let hit = world.accel.closest(o.into(), d.into(), f32::INFINITY);
                let hit = hit.unwrap_or_else(|| panic!("a ray from {origin} towards {target} leaked"));
                let p = world.frame.to_file(world.accel.surface(&hit).p);
                assert!((p - target).length() < 0.05, "ray towards {target} hit {p}");
                rays += 1;
            }
        }
    }
    println!("{rays} rays through vertices and edges, none leaked");
}

#[test]
fn grazing_rays_and_rays_leaving_a_surface() {
    let xml = format!(
        "<Scene>{}<Lights><AmbientLight>1 1 1</AmbientLight></Lights>{PLAIN}
         <VertexData>0 0 0\n-100 -2 -100\n100 -2 -100\n100 -2 100\n-100 -2 100</VertexData>
         <Objects><Sphere id=\"1\"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere>
         <Mesh id=\"2\"><Material>1</Material><Faces>2 4 3\n2 5 4</Faces></Mesh></Objects></Scene>",
        camera("0 0 10", "0 0 -1", 8, 1)
    );
    let (_dir, desc) = scene(&xml, &[]);
    let world = World::build(&desc).unwrap();
    let fr = world.frame;
    let w = |p: Vec3| glam::Vec3A::from(fr.matrix().transform_point3(p));
    let closest = |o: Vec3, d: Vec3| world.accel.closest(w(o), d.normalize().into(), f32::INFINITY);
    // Grazing the sphere: across its silhouette, hits inside, misses outside, and every
    // hit point on the surface.
    for i in 0..=200 {
        let b = 0.99 + i as f32 * 1e-4;
        let h = closest(Vec3::new(-5.0, b, 0.0), Vec3::X);
        if b < 0.9999 {
            let p = fr.to_file(world.accel.surface(&h.unwrap_or_else(|| panic!("grazing ray at {b} missed"))).p);
            assert!((p.length() - 1.0).abs() < 1e-4, "grazing hit at {b} off the surface: {p}");
        } else if b > 1.0001 {
            assert!(h.is_none(), "ray at {b} hit a sphere of radius 1");
        }
    }
    // Grazing the floor at ever shallower angles, aimed at its point (0, -2, 0).
    for k in 1..=6 {
        let slope = 10f32.powi(-k);
        let h = closest(Vec3::new(-50.0, -2.0 + 50.0 * slope, 0.0), Vec3::new(1.0, -slope, 0.0))
            .unwrap_or_else(|| panic!("a ray at slope {slope:e} missed the floor"));
        let p = fr.to_file(world.accel.surface(&h).p);
        assert!((p.y + 2.0).abs() < 1e-3 && p.x.is_finite(), "slope {slope:e}: hit {p}");
        // A ray within the floor's plane: no NaN, whatever it reports.
        let h = closest(Vec3::new(-50.0, -2.0, 30.0), Vec3::X);
        assert!(h.is_none_or(|h| h.t.is_finite()));
    }
    // Leaving the sphere's surface: outward (even almost tangent) nothing is hit; inward
    // the far side is, at the chord's length.
    for i in 0..64 {
        let a = i as f32 * 0.1;
        // Over the upper half, where nothing else is in the way.
        let n = Vec3::new(0.8 * a.cos(), 0.6, 0.8 * a.sin());
        let h = closest(n * 4.0, -n).unwrap();
        let sp = world.accel.surface(&h);
        let out = tessera_tracer::geometry::offset::spawn_origin(sp.p, sp.ng, world.shadow_epsilon);
        let tangent = n.cross(Vec3::Z).normalize();
        for lean in [1.0f32, 1e-2, 1e-3] {
            let d = (tangent + n * lean).normalize();
            let again = world.accel.closest(out, d.into(), f32::INFINITY);
            assert!(again.is_none_or(|a| a.instance != h.instance), "self-hit leaving the sphere at {n}, lean {lean}");
        }
        let inward = tessera_tracer::geometry::offset::spawn_origin(sp.p, -sp.ng, world.shadow_epsilon);
        let d = (-n + tangent * 0.5).normalize();
        let far = world.accel.closest(inward, d.into(), f32::INFINITY).expect("the far side");
        let chord = 2.0 * n.dot(-d) * fr.scale;
        assert!(
            (far.t - chord).abs() < 1e-3 * chord,
            "inside the sphere: t {} for a chord of {chord} (instance {} of {}, at {}, from {inward}, n {n} p {})",
            far.t,
            far.instance,
            h.instance,
            world.accel.surface(&far).p,
            sp.p
        );
    }
}

#[test]
fn a_camera_inside_a_sphere_sees_its_lit_inside() {
    let xml = format!(
        "<Scene><BackgroundColor>1000 0 1000</BackgroundColor>{}
         <Lights><AmbientLight>5 5 5</AmbientLight><PointLight id=\"1\"><Position>0 3 0</Position>
         <Intensity>500 500 500</Intensity></PointLight></Lights>{PLAIN}
         <VertexData>0 0 0</VertexData><Objects><Sphere id=\"1\"><Material>1</Material><Center>1</Center>
         <Radius>10</Radius></Sphere></Objects></Scene>",
        camera("1 -2 0.5", "0.3 -0.2 -1", 48, 1)
    );
    let (_dir, desc) = scene(&xml, &[]);
    let (img, _) = render(&desc);
    assert_eq!(non_finite(&img), 0);
    for px in img.data.chunks_exact(3) {
        assert!(px[0] != 1000.0 && px[1] > 5.0 * 0.5 * 0.99, "a pixel missed the sphere or is unlit: {px:?}");
    }
}

/// A dielectric scene: coloured spheres lit by ambient light alone behind `glass`.
fn behind_glass(glass: &str, background: &str) -> String {
    format!(
        "<Scene><MaxRecursionDepth>8</MaxRecursionDepth><BackgroundColor>{background}</BackgroundColor>{}
         <Lights><AmbientLight>1 1 1</AmbientLight></Lights>
         <Materials>
         <Material id=\"1\"><AmbientReflectance>200 30 30</AmbientReflectance></Material>
         <Material id=\"2\"><AmbientReflectance>30 200 30</AmbientReflectance></Material>
         <Material id=\"3\"><AmbientReflectance>30 30 200</AmbientReflectance></Material>
         {glass}</Materials>
         <VertexData>0 0 0\n-1.2 0.8 -4\n1.2 0.8 -4\n0 -1.2 -4\n0 0 0.5\n0 0 0.5</VertexData>
         <Objects>
         <Sphere id=\"1\"><Material>1</Material><Center>2</Center><Radius>0.7</Radius></Sphere>
         <Sphere id=\"2\"><Material>2</Material><Center>3</Center><Radius>0.7</Radius></Sphere>
         <Sphere id=\"3\"><Material>3</Material><Center>4</Center><Radius>0.7</Radius></Sphere>
         <Sphere id=\"4\"><Material>9</Material><Center>5</Center><Radius>1.5</Radius></Sphere>
         </Objects></Scene>",
        camera("0 0 4", "0 0 -1", 64, 1)
    )
}

#[test]
fn a_dielectric_of_index_one_is_invisible() {
    let glass = "<Material id=\"9\" type=\"dielectric\"><RefractionIndex>1</RefractionIndex></Material>";
    let none = "<Material id=\"9\"><AmbientReflectance>0 0 0</AmbientReflectance></Material>";
    let (_d1, with) = scene(&behind_glass(glass, "10 10 10"), &[]);
    let (_d2, mut without) = scene(&behind_glass(none, "10 10 10"), &[]);
    without.spheres.pop();
    let (a, _) = render(&with);
    let (b, _) = render(&without);
    let worst = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    let differ = a.data.chunks_exact(3).zip(b.data.chunks_exact(3)).filter(|(x, y)| x != y).count();
    println!("index-1 sphere: {differ} of {} pixels differ, by at most {worst}", a.data.len() / 3);
    // Rays pass straight through; only the silhouettes of what is behind may move by
    // the offsets of the two crossings.
    assert!(differ * 200 < a.data.len() / 3, "{differ} pixels changed behind an index-1 sphere");
}

#[test]
fn glass_never_creates_energy() {
    // No absorption, no lit terms: every path's weights sum to at most one, total
    // internal reflection included, so no pixel may outshine the brightest thing it can
    // see (the red ball, 200).
    let glass = "<Material id=\"9\" type=\"dielectric\"><RefractionIndex>2.4</RefractionIndex></Material>";
    let (_d, desc) = scene(&behind_glass(glass, "100 100 100"), &[]);
    let (img, _) = render(&desc);
    assert_eq!(non_finite(&img), 0);
    let max = img.data.iter().fold(0.0f32, |m, &v| m.max(v));
    let min = img.data.iter().fold(f32::INFINITY, |m, &v| m.min(v));
    println!("a diamond-index sphere over a background of 100: pixels in [{min}, {max}]");
    assert!(max <= 200.0 * 1.0001 && min >= 0.0, "glass made light: [{min}, {max}]");
}

#[test]
fn nested_dielectrics_render_what_is_inside() {
    // A glass ball with an opaque ball inside: the one in the middle of the image is
    // the inner ball seen through the outer one.
    let glass = "<Material id=\"9\" type=\"dielectric\"><RefractionIndex>1.5</RefractionIndex>
        <AbsorptionCoefficient>0.1 0.1 0.1</AbsorptionCoefficient></Material>";
    let mut xml = behind_glass(glass, "0 0 0");
    xml = xml.replace(
        "</Objects>",
        "<Sphere id=\"5\"><Material>2</Material><Center>6</Center><Radius>0.5</Radius></Sphere>
         <Sphere id=\"6\"><Material>9</Material><Center>6</Center><Radius>1.0</Radius></Sphere></Objects>",
    );
    let (_d, desc) = scene(&xml, &[]);
    let (img, _) = render(&desc);
    assert_eq!(non_finite(&img), 0);
    let c = ((32 * 64 + 32) * 3) as usize;
    let px = &img.data[c..c + 3];
    assert!(px[1] > 100.0 && px[0] < px[1] && px[2] < px[1], "the centre should show the green ball: {px:?}");
}

#[test]
fn absorption_over_long_paths_follows_beer_lambert() {
    // A slab of index 1 (no reflection) and length L in front of the camera: what comes
    // through is the background times exp(−c·L), down to e^−30.
    for (c, len) in [(1.0f32, 1.0f32), (0.01, 1000.0), (0.03, 1000.0)] {
        // Wide enough that no camera ray leaves through a side.
        let side = 1.0 + len * 0.02;
        let (x0, x1, z0, z1) = (-side, side, -1.0, -1.0 - len);
        let v: Vec<Vec3> = (0..8)
            .map(|i| {
                Vec3::new(
                    if i & 1 == 0 { x0 } else { x1 },
                    if i & 2 == 0 { x0 } else { x1 },
                    if i & 4 == 0 { z0 } else { z1 },
                )
            })
            .collect();
        // Twelve triangles of the box, wound to face out.
        let f: [[u32; 3]; 12] = [
            [0, 1, 2],
            [1, 3, 2],
            [4, 6, 5],
            [5, 6, 7],
            [0, 4, 1],
            [1, 4, 5],
            [2, 3, 6],
            [3, 7, 6],
            [0, 2, 4],
            [2, 6, 4],
            [1, 5, 3],
            [3, 5, 7],
        ];
        let xml = format!(
            "<Scene><MaxRecursionDepth>4</MaxRecursionDepth><ShadowRayEpsilon>1e-7</ShadowRayEpsilon>
             <BackgroundColor>1000 1000 1000</BackgroundColor>{}
             <Lights><AmbientLight>0 0 0</AmbientLight></Lights><Materials><Material id=\"1\" type=\"dielectric\">
             <RefractionIndex>1</RefractionIndex><AbsorptionCoefficient>{c} {c} {c}</AbsorptionCoefficient></Material></Materials>
             <VertexData>{}</VertexData><Objects><Mesh id=\"1\"><Material>1</Material><Faces>{}</Faces></Mesh></Objects></Scene>",
            camera("0 0 0", "0 0 -1", 4, 1).replace("-1 1 -1 1", "-1e-4 1e-4 -1e-4 1e-4"),
            vertex_data(&v),
            faces(&f)
        );
        let (_d, desc) = scene(&xml, &[]);
        let (img, _) = render(&desc);
        let expect = 1000.0 * (-(c as f64) * len as f64).exp();
        for &p in &img.data {
            assert!(((p as f64) / expect - 1.0).abs() < 1e-3, "c={c}, L={len}: {p} instead of {expect:e}");
        }
    }
}

#[test]
fn degenerate_input_renders_without_nan() {
    // Zero-area triangles (repeated and collinear vertices), a zero-radius sphere, an area
    // light of size 0, a PLY whose normals are NaN, an Up almost along Gaze, and a 179°
    // field of view.
    // Binary, so that the NaNs are bits in the file, as exporters write them.
    let mut ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n\
        property float z\nproperty float nx\nproperty float ny\nproperty float nz\nelement face 2\n\
        property list uchar int vertex_indices\nend_header\n"
        .to_vec();
    let nan = f32::NAN;
    let vertices = [
        [-300.0, -300.0, -3.0, nan, nan, nan],
        [300.0, -300.0, -3.0, 0.0, 0.0, 0.0],
        [300.0, 300.0, -3.0, nan, 0.0, 1.0],
        [-300.0, 300.0, -3.0, 0.0, 0.0, 1.0],
    ];
    for v in vertices {
        ply.extend(v.iter().flat_map(|x: &f32| x.to_le_bytes()));
    }
    for f in [[0i32, 1, 2], [0, 2, 3]] {
        ply.push(3);
        ply.extend(f.iter().flat_map(|i| i.to_le_bytes()));
    }
    let xml = "<Scene><Cameras><Camera id=\"1\" type=\"lookAt\"><Position>0 0 2</Position><GazePoint>0 0 -3</GazePoint>
        <Up>0.00001 0 -1</Up><FovY>179</FovY><NearDistance>1</NearDistance><ImageResolution>64 48</ImageResolution>
        <ImageName>out.exr</ImageName></Camera></Cameras>
        <Lights><AmbientLight>10 10 10</AmbientLight>
        <PointLight id=\"1\"><Position>0 0 1</Position><Intensity>100 100 100</Intensity></PointLight>
        <AreaLight id=\"2\"><Position>0 1 -1</Position><Normal>0 -1 0</Normal><Size>0</Size><Radiance>50 50 50</Radiance></AreaLight>
        </Lights>
        <Materials><Material id=\"1\"><AmbientReflectance>1 1 1</AmbientReflectance><DiffuseReflectance>1 1 1</DiffuseReflectance>
        <SpecularReflectance>1 1 1</SpecularReflectance><PhongExponent>10</PhongExponent></Material></Materials>
        <VertexData>0 0 -2\n0 0 -2\n1 1 -2\n2 2 -2\n3 3 -2</VertexData>
        <Objects>
        <Mesh id=\"1\"><Material>1</Material><Faces>1 2 3\n1 3 4\n3 4 5</Faces></Mesh>
        <Mesh id=\"2\" shadingMode=\"smooth\"><Material>1</Material><Faces plyFile=\"nan.ply\"/></Mesh>
        <Sphere id=\"3\"><Material>1</Material><Center>1</Center><Radius>0</Radius></Sphere>
        </Objects></Scene>";
    let (_d, mut desc) = scene(xml, &[("nan.ply", ply.as_slice())]);
    desc.cameras[0].num_samples = 4;
    let (img, _) = render(&desc);
    assert_eq!(non_finite(&img), 0, "degenerate input made NaN or inf");
    let lit = img.data.chunks_exact(3).filter(|p| p[0] > 10.0).count();
    assert!(lit > 0, "the PLY quad with NaN normals should be lit");
}

#[test]
fn ten_thousand_samples_accumulate_without_drift() {
    // An area light makes every sample different. The farm's accumulation (f64 within a
    // pixel, passes of 64 summed in f64) against the exact f64 sum of every sample alone,
    // and a plain f32 running sum for contrast.
    let xml = format!(
        "<Scene>{}<Lights><AmbientLight>0 0 0</AmbientLight><AreaLight id=\"1\"><Position>0 2 -3</Position>
         <Normal>0 -1 0</Normal><Size>3</Size><Radiance>300 300 300</Radiance></AreaLight></Lights>{PLAIN}
         <VertexData>-5 -1 0\n5 -1 0\n5 -1 -10\n-5 -1 -10\n0 0 -3</VertexData>
         <Objects><Mesh id=\"1\"><Material>1</Material><Faces>1 2 3\n1 3 4</Faces></Mesh>
         <Sphere id=\"2\"><Material>1</Material><Center>5</Center><Radius>0.8</Radius></Sphere></Objects></Scene>",
        camera("0 0.5 1", "0 -0.3 -1", 3, 10_000)
    );
    let (_d, desc) = scene(&xml, &[]);
    let world = World::build(&desc).unwrap();
    let (img, _) = render_image(&world, 0, |_, _| {});
    let (mut worst_ours, mut worst_f32) = (0.0f64, 0.0f64);
    for y in 0..3u32 {
        for x in 0..3u32 {
            let r = tessera_tracer::Rect { x, y, width: 1, height: 1 };
            let mut exact = 0.0f64;
            let mut naive = 0.0f32;
            for s in 0..10_000u32 {
                let (v, _) = tessera_tracer::render_rect(&world, 0, r, s..s + 1);
                exact += v[0] as f64;
                naive += v[0];
            }
            let exact = exact / 10_000.0;
            let ours = img.data[((y * 3 + x) * 3) as usize] as f64;
            worst_ours = worst_ours.max((ours / exact - 1.0).abs());
            worst_f32 = worst_f32.max((naive as f64 / 10_000.0 / exact - 1.0).abs());
        }
    }
    println!("10,000 samples: relative error {worst_ours:.2e} (ours) against {worst_f32:.2e} (an f32 running sum)");
    assert!(worst_ours < 2e-7, "accumulation drifted by {worst_ours:e}");
}
