//! The path tracer (HW6's `Renderer PathTracing`): one path per camera sample, its
//! throughput carried through diffuse, glossy and specular bounces up to
//! MaxRecursionDepth. What each `RendererParams` flag turns on:
//!
//! - `NextEventEstimation`: at every bounce off a BRDF, each object light and the
//!   environment is sampled, and weighed against the bounce ray by multiple importance
//!   sampling (the power heuristic) where both can reach the same light. Without it,
//!   object lights and the environment light only what bounce rays happen to hit.
//!   Point, spot, directional and parallelogram lights are sampled either way: no ray
//!   can hit them.
//! - `ImportanceSampling`: bounces are drawn by the cosine (density cos θ / π) for the
//!   diffuse part and from a Phong lobe cos^p about the mirror direction for the
//!   specular part, mixed by their weights, instead of uniformly over the hemisphere
//!   (1 / 2π).
//! - `RussianRoulette`: after the first bounce, a path goes on with the probability of
//!   its largest throughput channel (at most 1) and is weighted up by its inverse.
//!   MaxRecursionDepth still ends every path, so all flag sets converge to one image.
//!
//! A surface's BRDF is the course's (`brdf::reflected`, f · cos θi in its units), so a
//! path-traced scene lit only by point lights is the Whitted image plus indirect light.
//! Mirrors, conductors and dielectrics continue the path along their reflection (and a
//! dielectric along its refraction, picked by Fresnel); a material with both a plain
//! part and a mirror continues along one of them, picked by their weights.

use glam::{Vec2, Vec3A};
use std::f32::consts::PI;

use crate::brdf::{fresnel_conductor, fresnel_dielectric, reflect, reflected};
use crate::geometry::offset::spawn_origin;
use crate::material::Material;
use crate::sampling::{basis, cosine_about, uniform_about, SampleRng};
use crate::scene::desc::{MaterialKind, PathParams};
use crate::whitted::{absorb, glossy};
use crate::world::{World, NO_LIGHT};

/// Traces paths through one world and counts their rays.
pub struct PathTracer<'a> {
    pub world: &'a World,
    pub params: PathParams,
    pub rays: u64,
    /// The camera sample's shutter time in [0, 1].
    pub time: f32,
    /// The pixel's position on the image, for a background texture (as in Whitted).
    pub screen: Vec2,
}

/// The power heuristic's weight of a sample drawn with density `a` against another
/// strategy's `b`.
#[inline]
fn power(a: f32, b: f32) -> f32 {
    if a.is_infinite() {
        return 1.0;
    }
    let (a2, b2) = (a * a, b * b);
    if a2 + b2 > 0.0 {
        a2 / (a2 + b2)
    } else {
        0.0
    }
}

/// Where the last bounce off a BRDF left from: what a light the next ray hits weighs
/// that ray against.
#[derive(Clone, Copy)]
struct Bounce {
    origin: Vec3A,
    ng: Vec3A,
    /// The bounce direction's density; ∞ after a specular bounce (or the camera), which
    /// no light sample could have drawn.
    pdf: f32,
}

impl<'a> PathTracer<'a> {
    pub fn new(world: &'a World, params: PathParams) -> Self {
        PathTracer { world, params, rays: 0, time: 0.0, screen: Vec2::ZERO }
    }

    /// With `ImportanceSampling`, the share of bounces drawn from the specular lobe
    /// rather than by the cosine: the specular part's weight against the diffuse's, at
    /// most 0.9 so that the cosine still reaches every direction a BRDF lights.
    #[inline]
    fn lobe_share(&self, m: &Material) -> f32 {
        if !self.params.importance || m.specular == Vec3A::ZERO {
            return 0.0;
        }
        let (kd, ks) = (m.diffuse.max_element(), m.specular.max_element());
        (ks / (kd + ks)).min(0.9)
    }

    /// A bounce direction off `ns` (`wo` the way back): uniform; or, importance
    /// sampled, by the cosine or from the Phong lobe cos^p about the mirror direction,
    /// around which every course BRDF's specular part peaks.
    #[inline]
    fn bounce(&self, m: &Material, ns: Vec3A, wo: Vec3A, rng: &mut SampleRng) -> Vec3A {
        let (u1, u2) = (rng.next_f32(), rng.next_f32());
        if !self.params.importance {
            return uniform_about(ns, u1, u2);
        }
        let share = self.lobe_share(m);
        if share > 0.0 && rng.next_f32() < share {
            let r = reflect(-wo, ns).normalize();
            let cos_a = u1.powf(1.0 / (m.phong_exponent + 1.0));
            let sin_a = (1.0 - cos_a * cos_a).max(0.0).sqrt();
            let phi = 2.0 * PI * u2;
            let (t, b) = basis(r);
            (t * (sin_a * phi.cos()) + b * (sin_a * phi.sin()) + r * cos_a).normalize()
        } else {
            cosine_about(ns, u1, u2)
        }
    }

    /// The density with which `bounce` draws `wi`.
    #[inline]
    fn bounce_pdf(&self, m: &Material, ns: Vec3A, wo: Vec3A, wi: Vec3A) -> f32 {
        let cos = ns.dot(wi);
        if !self.params.importance {
            return if cos > 0.0 { 1.0 / (2.0 * PI) } else { 0.0 };
        }
        let share = self.lobe_share(m);
        let mut pdf = (1.0 - share) * cos.max(0.0) / PI;
        if share > 0.0 {
            let cos_a = reflect(-wo, ns).normalize().dot(wi);
            if cos_a > 0.0 {
                let p = m.phong_exponent;
                pdf += share * (p + 1.0) / (2.0 * PI) * cos_a.powf(p);
            }
        }
        pdf
    }

    /// Radiance along o + t·d from the camera.
    pub fn trace(&mut self, mut o: Vec3A, mut d: Vec3A, rng: &mut SampleRng) -> Vec3A {
        let w = self.world;
        let nee = self.params.next_event;
        let mut radiance = Vec3A::ZERO;
        let mut beta = Vec3A::ONE;
        let mut last = Bounce { origin: o, ng: Vec3A::Z, pdf: f32::INFINITY };
        // The dielectric the path is inside, by its absorption coefficient.
        let mut inside: Option<Vec3A> = None;
        for depth in 0.. {
            self.rays += 1;
            let hit = w.accel.hit_at_depth(o, d, depth, self.time);
            let Some(hit) = hit else {
                let escaped = match &w.env {
                    Some(env) => {
                        // Weighed against the environment's own sample at the last bounce.
                        let weight =
                            if nee && last.pdf.is_finite() { power(last.pdf, env.pdf(last.ng, d)) } else { 1.0 };
                        env.radiance(d) * weight
                    }
                    None if depth == 0 => w.textures.background(self.screen).unwrap_or(w.background),
                    None => w.background,
                };
                radiance += beta * escaped;
                break;
            };
            beta = absorb(beta, inside, hit.t);
            let sp = w.accel.surface(&hit);
            let mut textured = None;
            let (m, ns) = match w.seen(&hit, &sp, &mut textured) {
                Ok(seen) => seen,
                Err(r) => {
                    radiance += beta * r;
                    break;
                }
            };
            let front = d.dot(sp.ng) < 0.0;
            let (ng, ns) = if front { (sp.ng, ns) } else { (-sp.ng, -ns) };
            let wo = -d;

            if front && m.emission != Vec3A::ZERO {
                let light = w.light_of_material[sp.material as usize];
                let weight = if nee && last.pdf.is_finite() && light != NO_LIGHT {
                    power(last.pdf, w.lights[light as usize].pdf_of_hit(last.origin, sp.p, sp.ng))
                } else {
                    1.0
                };
                radiance += beta * m.emission * weight;
            }
            if depth >= w.max_depth {
                break;
            }

            // Inside a dielectric its own surface is not lit (as in Whitted).
            let lit = front || m.kind != MaterialKind::Dielectric;
            let has_brdf = lit && (m.diffuse != Vec3A::ZERO || m.specular != Vec3A::ZERO);
            let up = spawn_origin(sp.p, ng, w.shadow_epsilon);
            if has_brdf {
                radiance += beta * self.direct(m, up, sp.p, ng, ns, wo, rng);
            }

            // The specular part's weight, against the BRDF's (their largest channels).
            let specular = match m.kind {
                MaterialKind::Plain => 0.0,
                MaterialKind::Mirror | MaterialKind::Conductor => m.mirror.max_element(),
                MaterialKind::Dielectric => 1.0,
            };
            let plain = if has_brdf { (m.diffuse + m.specular).max_element() } else { 0.0 };
            if specular + plain <= 0.0 {
                break;
            }
            let p_specular = specular / (specular + plain);
            if rng.next_f32() < p_specular {
                let cos_i = wo.dot(ns).clamp(0.0, 1.0);
                let (weight, dir, origin) = match m.kind {
                    MaterialKind::Dielectric => {
                        let (n1, n2) = if front { (1.0, m.eta) } else { (m.eta, 1.0) };
                        let r = glossy(reflect(d, ns).normalize(), m.roughness, rng);
                        match fresnel_dielectric(cos_i, n1, n2) {
                            Some((fr, cos_t)) if rng.next_f32() >= fr => {
                                let ratio = n1 / n2;
                                let t =
                                    glossy((d * ratio + ns * (ratio * cos_i - cos_t)).normalize(), m.roughness, rng);
                                inside = if front { Some(m.absorption) } else { None };
                                (Vec3A::ONE, t, spawn_origin(sp.p, -ng, w.shadow_epsilon))
                            }
                            _ => (Vec3A::ONE, r, up),
                        }
                    }
                    kind => {
                        let r = glossy(reflect(d, ns).normalize(), m.roughness, rng);
                        let f =
                            if kind == MaterialKind::Conductor { fresnel_conductor(cos_i, m.eta, m.k) } else { 1.0 };
                        (m.mirror * f, r, up)
                    }
                };
                beta *= weight / p_specular;
                last = Bounce { origin, ng, pdf: f32::INFINITY };
                o = origin;
                d = dir;
            } else {
                let wi = self.bounce(m, ns, wo, rng);
                let pdf = self.bounce_pdf(m, ns, wo, wi);
                if wi.dot(ng) <= 0.0 || wi.dot(ns) <= 0.0 || pdf <= 0.0 {
                    break;
                }
                beta *= reflected(m, ns, wi, wo) / (pdf * (1.0 - p_specular));
                last = Bounce { origin: up, ng, pdf };
                o = up;
                d = wi;
            }
            if beta == Vec3A::ZERO {
                break;
            }
            if self.params.russian_roulette && depth >= 1 {
                let survive = beta.max_element().min(1.0);
                if rng.next_f32() >= survive {
                    break;
                }
                beta /= survive;
            }
        }
        radiance
    }

    /// Light arriving straight from the lights at a point with a BRDF: every light
    /// sampled once, object lights and the environment only with next-event estimation.
    #[allow(clippy::too_many_arguments)]
    fn direct(
        &mut self,
        m: &Material,
        origin: Vec3A,
        p: Vec3A,
        ng: Vec3A,
        ns: Vec3A,
        wo: Vec3A,
        rng: &mut SampleRng,
    ) -> Vec3A {
        let w = self.world;
        let mut sum = Vec3A::ZERO;
        for light in &w.lights {
            let emitter = light.is_object();
            if emitter && !self.params.next_event {
                continue;
            }
            let Some(ls) = light.illuminate(p, origin, rng) else { continue };
            if ls.wi.dot(ng) <= 0.0 {
                continue;
            }
            self.rays += 1;
            if w.accel.occluded_at(origin, ls.wi, ls.distance, self.time) {
                continue;
            }
            let weight = if emitter { power(ls.pdf, self.bounce_pdf(m, ns, wo, ls.wi)) } else { 1.0 };
            sum += reflected(m, ns, ls.wi, wo) * ls.irradiance * weight;
        }
        if let (Some(env), true) = (&w.env, self.params.next_event) {
            if let Some((wi, value)) = env.sample(ng, rng) {
                self.rays += 1;
                if !w.accel.occluded_at(origin, wi, f32::INFINITY, self.time) {
                    let weight = power(env.pdf(ng, wi), self.bounce_pdf(m, ns, wo, wi));
                    sum += reflected(m, ns, wi, wo) * value * weight;
                }
            }
        }
        sum
    }
}

#[cfg(test)]
mod tests {
    use crate::render::{render_rect, Rect};
    use crate::scene::parse_scene;
    use crate::World;
    use std::path::Path;

    /// A sphere filling the view of a camera inside a uniform white background (which
    /// every escaping path sees), with `material` and `params`.
    fn furnace(brdf: &str, material: &str, params: &str) -> f64 {
        furnace_lit(Path::new("furnace.xml"), "<BackgroundColor>1 1 1</BackgroundColor>", brdf, material, params)
    }

    /// The furnace's mean pixel, with `lighting` (the background or a light) given as
    /// scene elements, in a file at `file`.
    fn furnace_lit(file: &Path, lighting: &str, brdf: &str, material: &str, params: &str) -> f64 {
        let text = format!(
            r#"<Scene><MaxRecursionDepth>40</MaxRecursionDepth>{lighting}
            <Cameras><Camera id="1"><Position>0 0 3</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
            <NearPlane>-0.05 0.05 -0.05 0.05</NearPlane><NearDistance>1</NearDistance>
            <ImageResolution>8 8</ImageResolution><NumSamples>1024</NumSamples><ImageName>f.exr</ImageName>
            <Renderer>PathTracing</Renderer><RendererParams>{params}</RendererParams></Camera></Cameras>
            <BRDFs>{brdf}</BRDFs><Materials>{material}</Materials>
            <VertexData>0 0 0</VertexData>
            <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects>
            </Scene>"#
        );
        let desc = parse_scene(file, &text).unwrap();
        assert!(desc.warnings.is_empty(), "{:?}", desc.warnings);
        let world = World::build(&desc).unwrap();
        let (sums, _) = render_rect(&world, 0, Rect::full(8, 8), 0..1024);
        sums.iter().map(|&v| f64::from(v)).sum::<f64>() / (sums.len() as f64 * 1024.0)
    }

    const ALL_FLAGS: [&str; 4] = [
        "",
        "ImportanceSampling",
        "NextEventEstimation RussianRoulette",
        "NextEventEstimation ImportanceSampling RussianRoulette",
    ];

    #[test]
    fn a_white_lambertian_sphere_disappears_in_a_white_furnace() {
        // The normalised BRDFs with no specular part are Lambert's kd/π: a white one
        // scatters all it receives, so the sphere returns the background's 1 (within the
        // noise of 1,024 samples), under every flag set.
        for brdf in [
            r#"<ModifiedPhong id="1" normalized="true"><Exponent>20</Exponent></ModifiedPhong>"#,
            r#"<ModifiedBlinnPhong id="1" normalized="true"><Exponent>20</Exponent></ModifiedBlinnPhong>"#,
        ] {
            let white = r#"<Material id="1" BRDF="1"><DiffuseReflectance>1 1 1</DiffuseReflectance></Material>"#;
            for flags in ALL_FLAGS {
                let v = furnace(brdf, white, flags);
                assert!((v - 1.0).abs() < 0.01, "{brdf} with `{flags}`: {v}");
            }
        }
    }

    #[test]
    fn every_brdf_at_its_energy_conserving_setting_disappears_in_the_furnace() {
        // The course's BRDFs without a 1/π (HW1's shading, the original and the
        // unnormalised modified ones) are Lambert's at kd = 1/π; Torrance-Sparrow's
        // diffuse part has its 1/π, so kd = 1.
        let inv_pi = 1.0 / std::f64::consts::PI;
        for (brdf, kd) in [
            ("", inv_pi),
            (r#"<OriginalPhong id="1"><Exponent>20</Exponent></OriginalPhong>"#, inv_pi),
            (r#"<OriginalBlinnPhong id="1"><Exponent>20</Exponent></OriginalBlinnPhong>"#, inv_pi),
            (r#"<ModifiedPhong id="1"><Exponent>20</Exponent></ModifiedPhong>"#, inv_pi),
            (r#"<ModifiedBlinnPhong id="1"><Exponent>20</Exponent></ModifiedBlinnPhong>"#, inv_pi),
            (r#"<TorranceSparrow id="1"><Exponent>20</Exponent></TorranceSparrow>"#, 1.0),
        ] {
            let link = if brdf.is_empty() { "" } else { r#" BRDF="1""# };
            let white =
                format!(r#"<Material id="1"{link}><DiffuseReflectance>{kd} {kd} {kd}</DiffuseReflectance></Material>"#);
            for flags in ALL_FLAGS {
                let v = furnace(brdf, &white, flags);
                assert!((v - 1.0).abs() < 0.01, "`{brdf}` with `{flags}`: {v}");
            }
        }
    }

    #[test]
    fn a_grey_sphere_in_the_furnace_returns_its_albedo() {
        // Albedo a: the sphere is convex, so each path leaves after one bounce and the
        // pixel is a (the background times the albedo), whatever the flags.
        let brdf = r#"<ModifiedPhong id="1" normalized="true"><Exponent>20</Exponent></ModifiedPhong>"#;
        let grey = r#"<Material id="1" BRDF="1"><DiffuseReflectance>0.5 0.5 0.5</DiffuseReflectance></Material>"#;
        for flags in ALL_FLAGS {
            let v = furnace(brdf, grey, flags);
            assert!((v - 0.5).abs() < 0.01, "`{flags}`: {v}");
        }
        // Half diffuse, half a normalised Phong lobe: energy is kept within the 5% that
        // brdf.rs allows the course's normalisation at grazing angles.
        let both = r#"<Material id="1" BRDF="1"><DiffuseReflectance>0.5 0.5 0.5</DiffuseReflectance>
            <SpecularReflectance>0.5 0.5 0.5</SpecularReflectance></Material>"#;
        let v = furnace(brdf, both, "ImportanceSampling");
        assert!(v <= 1.05, "{v}");
        // Drawn from the lobe or uniformly, a glossy sphere converges to one value: the
        // lobe's density is the one its samples are weighted by.
        for brdf in
            [brdf, r#"<ModifiedBlinnPhong id="1" normalized="true"><Exponent>60</Exponent></ModifiedBlinnPhong>"#]
        {
            let glossy = r#"<Material id="1" BRDF="1"><DiffuseReflectance>0.2 0.2 0.2</DiffuseReflectance>
                <SpecularReflectance>0.6 0.6 0.6</SpecularReflectance></Material>"#;
            let (lobe, uniform) = (furnace(brdf, glossy, "ImportanceSampling"), furnace(brdf, glossy, ""));
            assert!((lobe / uniform - 1.0).abs() < 0.01, "{brdf}: {lobe} drawn from the lobe, {uniform} uniformly");
        }
    }

    #[test]
    fn a_white_sphere_disappears_under_a_uniform_environment_light() {
        // The same furnace lit by a SphericalDirectionalLight of constant radiance 1:
        // next-event estimation samples it (with each of its samplers) and MIS weighs
        // those samples against the bounces that escape to it.
        let dir = tempfile::tempdir().unwrap();
        let mut env = crate::HdrImage::new(16, 8);
        env.data.fill(1.0);
        env.write_exr(&dir.path().join("white.exr")).unwrap();
        let brdf = r#"<ModifiedPhong id="1" normalized="true"><Exponent>20</Exponent></ModifiedPhong>"#;
        let white = r#"<Material id="1" BRDF="1"><DiffuseReflectance>1 1 1</DiffuseReflectance></Material>"#;
        for sampler in ["uniform", "cosine", "importance"] {
            let lighting = format!(
                r#"<Textures><Images><Image id="1">white.exr</Image></Images></Textures>
                <Lights><SphericalDirectionalLight id="1" sampler="{sampler}"><ImageId>1</ImageId>
                </SphericalDirectionalLight></Lights>"#
            );
            for flags in ALL_FLAGS {
                let v = furnace_lit(&dir.path().join("furnace.xml"), &lighting, brdf, white, flags);
                assert!((v - 1.0).abs() < 0.01, "sampler {sampler}, `{flags}`: {v}");
            }
        }
    }
}
