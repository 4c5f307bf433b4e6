//! Environment lights (SphericalDirectionalLight): an HDR image around the scene, in the
//! course's lat-long or light-probe mapping. It is the radiance of every ray that escapes,
//! and it lights surfaces by sampled directions — uniform over the hemisphere (the
//! course's default), cosine-weighted, or by importance (the map's luminance × sin θ,
//! combined with cosine sampling by one-sample multiple importance sampling).

use glam::{Vec2, Vec3A};
use std::f32::consts::PI;

use crate::image::HdrImage;
use crate::sampling::{basis, SampleRng};
use crate::scene::desc::{EnvSampler, Mapping};

/// Lat-long: u = (1 + atan2(dx, −dz)/π)/2, v = acos(dy)/π.
pub fn latlong_uv(d: Vec3A) -> Vec2 {
    let u = (1.0 + d.x.atan2(-d.z) / PI) * 0.5;
    let v = d.y.clamp(-1.0, 1.0).acos() / PI;
    Vec2::new(u, v)
}

/// The direction of lat-long coordinates (the inverse of `latlong_uv`).
pub fn latlong_dir(uv: Vec2) -> Vec3A {
    let phi = (2.0 * uv.x - 1.0) * PI;
    let theta = uv.y * PI;
    let s = theta.sin();
    Vec3A::new(s * phi.sin(), theta.cos(), -s * phi.cos())
}

/// Light probe: r = acos(−dz) / (π·√(dx² + dy²)), u = (r·dx + 1)/2, v = (−r·dy + 1)/2. At
/// the centre (dx = dy = 0, looking down −z) r·dx → 0; at the back (dz = 1) the direction
/// maps to the rim, which is one point of the sphere spread over a circle.
pub fn probe_uv(d: Vec3A) -> Vec2 {
    let h = (d.x * d.x + d.y * d.y).sqrt();
    if h < 1e-7 {
        // The centre, or (dz = +1) the rim, where any point of the circle is right.
        return if d.z <= 0.0 { Vec2::new(0.5, 0.5) } else { Vec2::new(1.0, 0.5) };
    }
    let r = (-d.z).clamp(-1.0, 1.0).acos() / (PI * h);
    Vec2::new((r * d.x + 1.0) * 0.5, (-r * d.y + 1.0) * 0.5)
}

/// The direction of probe coordinates (the inverse of `probe_uv` inside the disc).
pub fn probe_dir(uv: Vec2) -> Vec3A {
    let (x, y) = (2.0 * uv.x - 1.0, -(2.0 * uv.y - 1.0));
    let r = (x * x + y * y).sqrt();
    if r < 1e-9 {
        return Vec3A::new(0.0, 0.0, -1.0);
    }
    let theta = r * PI;
    let s = theta.sin();
    Vec3A::new(s * x / r, s * y / r, -theta.cos())
}

/// A piecewise-constant 1D distribution with its CDF.
#[derive(Debug, Clone)]
struct Distribution1D {
    func: Vec<f32>,
    cdf: Vec<f32>,
    integral: f32,
}

impl Distribution1D {
    fn new(func: Vec<f32>) -> Self {
        let n = func.len();
        let mut cdf = vec![0.0f32; n + 1];
        let mut acc = 0.0f64;
        for i in 0..n {
            acc += func[i] as f64 / n as f64;
            cdf[i + 1] = acc as f32;
        }
        let integral = acc as f32;
        if integral > 0.0 {
            for c in &mut cdf {
                *c /= integral;
            }
        } else {
            for (i, c) in cdf.iter_mut().enumerate() {
                *c = i as f32 / n as f32;
            }
        }
        cdf[n] = 1.0;
        Distribution1D { func, cdf, integral }
    }

    /// A continuous sample in [0, 1) and the cell it fell in.
    fn sample(&self, u: f32) -> (f32, usize) {
        let n = self.func.len();
        let i = self.cdf.partition_point(|&c| c <= u).saturating_sub(1).min(n - 1);
        let width = self.cdf[i + 1] - self.cdf[i];
        let du = if width > 0.0 { (u - self.cdf[i]) / width } else { 0.5 };
        (((i as f32 + du) / n as f32).min(0.999_999_9), i)
    }

    fn pdf(&self, i: usize) -> f32 {
        if self.integral > 0.0 {
            self.func[i] / self.integral
        } else {
            1.0
        }
    }
}

/// A 2D piecewise-constant distribution over [0,1)²: a marginal over rows and one
/// conditional per row (Pharr, Jakob and Humphreys, PBRT 3e §13.6.7).
#[derive(Debug, Clone)]
pub struct Distribution2D {
    rows: Vec<Distribution1D>,
    marginal: Distribution1D,
}

impl Distribution2D {
    pub fn new(width: usize, height: usize, f: impl Fn(usize, usize) -> f32) -> Self {
        let rows: Vec<Distribution1D> =
            (0..height).map(|y| Distribution1D::new((0..width).map(|x| f(x, y).max(0.0)).collect())).collect();
        let marginal = Distribution1D::new(rows.iter().map(|r| r.integral).collect());
        Distribution2D { rows, marginal }
    }

    pub fn sample(&self, u: f32, v: f32) -> (Vec2, f32) {
        let (sv, row) = self.marginal.sample(v);
        let (su, col) = self.rows[row].sample(u);
        (Vec2::new(su, sv), self.marginal.pdf(row) * self.rows[row].pdf(col))
    }

    pub fn pdf(&self, uv: Vec2) -> f32 {
        let h = self.rows.len();
        let w = self.rows[0].func.len();
        let row = ((uv.y * h as f32) as usize).min(h - 1);
        let col = ((uv.x * w as f32) as usize).min(w - 1);
        self.marginal.pdf(row) * self.rows[row].pdf(col)
    }
}

#[inline]
fn luminance(c: Vec3A) -> f32 {
    0.2126 * c.x + 0.7152 * c.y + 0.0722 * c.z
}

#[derive(Debug)]
pub struct EnvMap {
    image: HdrImage,
    mapping: Mapping,
    pub sampler: EnvSampler,
    /// For importance sampling: per normal direction (a lat-long grid of `MASS_GRID`),
    /// the share of the map's light that lies above that normal's horizon.
    upper_mass: Vec<f32>,
    /// For importance sampling: per normal direction of `MASS_GRID`, a distribution over
    /// the map's `MASS_CELLS` of light × the cosine to that normal.
    product: Vec<Distribution1D>,
    /// For importance sampling: within each cell, the light of its texels.
    cells: Vec<Cell>,
    /// The texel grid the cells divide (the lat-long map's own, or `PROBE_GRID`).
    fine: (usize, usize),
}

/// One cell of `MASS_CELLS`: the texels [x0, x0 + nx) × [y0, y0 + ny) of the fine grid and
/// the distribution of light among them.
#[derive(Debug)]
struct Cell {
    x0: usize,
    y0: usize,
    nx: usize,
    ny: usize,
    light: Distribution2D,
}

/// The normals' grid of `EnvMap::upper_mass`, and the coarse grid of the map it sums.
const MASS_GRID: (usize, usize) = (32, 16);
const MASS_CELLS: (usize, usize) = (64, 32);

/// Added to the cosine in the product table: a bin's normals and a cell's directions
/// spread over about 6° each, so a cell just below the bin centre's horizon may be above
/// the actual normal's; weighting it as if slightly above keeps such directions from
/// being drawn too rarely (fireflies).
const HORIZON_SLACK: f32 = 0.2;

/// The lat-long grid of the importance distribution for probe maps (lat-long maps use
/// their own resolution).
const PROBE_GRID: (usize, usize) = (1024, 512);

impl EnvMap {
    /// Texels of the map itself (the importance distribution is extra).
    pub fn texel_count(&self) -> u64 {
        self.image.width as u64 * self.image.height as u64
    }

    /// Takes a sanitised image (no NaN, inf or negative values).
    pub fn new(image: HdrImage, mapping: Mapping, sampler: EnvSampler) -> Self {
        let mut env = EnvMap {
            image,
            mapping,
            sampler,
            upper_mass: Vec::new(),
            product: Vec::new(),
            cells: Vec::new(),
            fine: (0, 0),
        };
        if sampler == EnvSampler::Importance {
            let (w, h) = match mapping {
                Mapping::LatLong => (env.image.width as usize, env.image.height as usize),
                Mapping::Probe => PROBE_GRID,
            };
            // Light per texel of the lat-long grid, times sin θ: light per solid angle.
            let fine: Vec<f32> = (0..w * h)
                .map(|k| {
                    let (x, y) = (k % w, k / w);
                    let uv = Vec2::new((x as f32 + 0.5) / w as f32, (y as f32 + 0.5) / h as f32);
                    let l = match mapping {
                        Mapping::LatLong => luminance(env.texel(x as i64, y as i64)),
                        Mapping::Probe => luminance(env.radiance(latlong_dir(uv))),
                    };
                    (l * (uv.y * PI).sin()).max(0.0)
                })
                .collect();
            let (masses, dirs, cells) = coarse_cells(&fine, w, h);
            env.upper_mass = upper_mass(&masses, &dirs);
            env.product = product_table(&masses, &dirs);
            env.cells = cells;
            env.fine = (w, h);
        }
        env
    }

    /// The probability of drawing the cosine strategy at a point whose normal falls in
    /// `bin` of `MASS_GRID` (`normal_bin`). Map
    /// samples below the horizon carry nothing, so where little of the map's light is
    /// above it the cosine strategy gets more of the samples, and the map more where much
    /// is. Any such choice that depends on `n` alone keeps the one-sample MIS estimate
    /// unbiased: `pdf` uses the same share.
    fn cosine_share(&self, bin: usize) -> f32 {
        match self.upper_mass.get(bin) {
            Some(&above) => (1.0 - above).clamp(0.1, 0.9),
            None => 1.0,
        }
    }

    fn texel(&self, x: i64, y: i64) -> Vec3A {
        let (w, h) = (self.image.width as i64, self.image.height as i64);
        let x = x.rem_euclid(w);
        let y = y.clamp(0, h - 1);
        let i = (y * w + x) as usize * 3;
        Vec3A::new(self.image.data[i], self.image.data[i + 1], self.image.data[i + 2])
    }

    /// Radiance arriving along direction `d` (from the environment towards -d... i.e.
    /// seen when looking along `d`), bilinearly interpolated.
    pub fn radiance(&self, d: Vec3A) -> Vec3A {
        let d = d.normalize_or(Vec3A::NEG_Z);
        let uv = match self.mapping {
            Mapping::LatLong => latlong_uv(d),
            Mapping::Probe => probe_uv(d),
        };
        let fx = uv.x * self.image.width as f32 - 0.5;
        let fy = uv.y * self.image.height as f32 - 0.5;
        let (x0, y0) = (fx.floor(), fy.floor());
        let (tx, ty) = (fx - x0, fy - y0);
        let (x0, y0) = (x0 as i64, y0 as i64);
        // Lat-long wraps around in u (the seam); the probe's edge clamps.
        let wrap = |x: i64| if self.mapping == Mapping::LatLong { x } else { x.clamp(0, self.image.width as i64 - 1) };
        let a = self.texel(wrap(x0), y0) * (1.0 - tx) + self.texel(wrap(x0 + 1), y0) * tx;
        let b = self.texel(wrap(x0), y0 + 1) * (1.0 - tx) + self.texel(wrap(x0 + 1), y0 + 1) * tx;
        a * (1.0 - ty) + b * ty
    }

    /// Solid-angle density of the product strategy for normals in `bin`, in direction `d`:
    /// the probability of `d`'s cell (light × cosine), times the density of `d`'s texel
    /// among the cell's (light alone).
    fn product_pdf(&self, bin: usize, d: Vec3A) -> f32 {
        let Some(table) = self.product.get(bin) else { return 0.0 };
        let uv = latlong_uv(d);
        let sin_theta = (uv.y * PI).sin();
        if sin_theta <= 0.0 || table.integral <= 0.0 {
            return 0.0;
        }
        let (w, h) = self.fine;
        let (x, y) = (((uv.x * w as f32) as usize).min(w - 1), ((uv.y * h as f32) as usize).min(h - 1));
        let (cw, ch) = MASS_CELLS;
        let index = cell_of_texel(x, y, w, h);
        let cell = &self.cells[index];
        let local = Vec2::new(
            (uv.x * w as f32 - cell.x0 as f32) / cell.nx as f32,
            (uv.y * h as f32 - cell.y0 as f32) / cell.ny as f32,
        );
        let p_cell = table.pdf(index) / (cw * ch) as f32;
        // The cell's local unit square covers nx/w × ny/h of the lat-long square.
        let p_uv = p_cell * cell.light.pdf(local.clamp(Vec2::ZERO, Vec2::splat(0.999_999_9))) * (w * h) as f32
            / (cell.nx * cell.ny) as f32;
        p_uv / (2.0 * PI * PI * sin_theta)
    }

    /// The density (per solid angle, over the whole sphere) with which `sample` draws
    /// `wi` around `n`. The map's strategy also draws directions below the horizon (they
    /// carry nothing); keeping them in the density is what keeps the one-sample MIS
    /// estimate f / (c·p_cos + (1 − c)·p_map) unbiased, c the `cosine_share` at `n`.
    pub fn pdf(&self, n: Vec3A, wi: Vec3A) -> f32 {
        let cos = n.dot(wi);
        match self.sampler {
            EnvSampler::Uniform if cos > 0.0 => 1.0 / (2.0 * PI),
            EnvSampler::Cosine if cos > 0.0 => cos / PI,
            EnvSampler::Importance => self.importance_pdf(normal_bin(n), cos, wi),
            _ => 0.0,
        }
    }

    /// The importance sampler's mixture density, `cos` being n·wi.
    fn importance_pdf(&self, bin: usize, cos: f32, wi: Vec3A) -> f32 {
        let c = self.cosine_share(bin);
        c * (cos.max(0.0) / PI) + (1.0 - c) * self.product_pdf(bin, wi)
    }

    /// A direction over the hemisphere of `n` and the radiance it brings divided by its
    /// density (the course's estimator: radiance × cos / pdf, the cosine applied by the
    /// caller as for a directional light). `None` when the sample carries nothing.
    pub fn sample(&self, n: Vec3A, rng: &mut SampleRng) -> Option<(Vec3A, Vec3A)> {
        let (u1, u2) = (rng.next_f32(), rng.next_f32());
        let (t, b) = basis(n);
        let local = |x: f32, y: f32, z: f32| t * x + b * y + n * z;
        // The normal's bin, looked up once for the strategy choice and the density.
        let bin = if self.sampler == EnvSampler::Importance { normal_bin(n) } else { 0 };
        let wi = match self.sampler {
            EnvSampler::Uniform => {
                let z = u1;
                let r = (1.0 - z * z).max(0.0).sqrt();
                let phi = 2.0 * PI * u2;
                local(r * phi.cos(), r * phi.sin(), z)
            }
            EnvSampler::Cosine => cosine_dir(u1, u2, local),
            EnvSampler::Importance => {
                let choose = rng.next_f32();
                if choose < self.cosine_share(bin) {
                    cosine_dir(u1, u2, local)
                } else {
                    // A cell by light × cosine, then a texel in it by its light.
                    let table = self.product.get(bin)?;
                    let (_, index) = table.sample(u1);
                    let cell = &self.cells[index];
                    let (local, _) = cell.light.sample(u2, rng.next_f32());
                    let (w, h) = self.fine;
                    let u = (cell.x0 as f32 + local.x * cell.nx as f32) / w as f32;
                    let v = (cell.y0 as f32 + local.y * cell.ny as f32) / h as f32;
                    latlong_dir(Vec2::new(u, v))
                }
            }
        };
        let cos = n.dot(wi);
        let pdf = match self.sampler {
            EnvSampler::Importance => self.importance_pdf(bin, cos, wi),
            _ => self.pdf(n, wi),
        };
        if cos <= 0.0 || pdf <= 0.0 || !pdf.is_finite() {
            return None;
        }
        Some((wi, self.radiance(wi) / pdf))
    }
}

/// The index of `n`'s direction in the lat-long grid `MASS_GRID`.
fn normal_bin(n: Vec3A) -> usize {
    let (gw, gh) = MASS_GRID;
    latlong_cell(latlong_uv(n), gw, gh)
}

/// The `MASS_CELLS` cell of texel (x, y) of a w × h grid.
fn cell_of_texel(x: usize, y: usize, w: usize, h: usize) -> usize {
    let (cw, ch) = MASS_CELLS;
    (y * ch / h) * cw + x * cw / w
}

fn latlong_cell(uv: Vec2, w: usize, h: usize) -> usize {
    let i = ((uv.x * w as f32) as usize).min(w - 1);
    let j = ((uv.y * h as f32) as usize).min(h - 1);
    j * w + i
}

/// The fine grid's light summed into `MASS_CELLS` (texel (x, y) belongs to cell
/// (x·cw / w, y·ch / h)), each cell's centre direction, and each cell's own distribution.
fn coarse_cells(fine: &[f32], w: usize, h: usize) -> (Vec<f64>, Vec<Vec3A>, Vec<Cell>) {
    let (cw, ch) = MASS_CELLS;
    // The first texel of cell c along an axis of n texels and k cells: ⌈c·n / k⌉.
    let start = |c: usize, n: usize, k: usize| (c * n).div_ceil(k);
    let mut masses = Vec::with_capacity(cw * ch);
    let mut cells = Vec::with_capacity(cw * ch);
    for cy in 0..ch {
        for cx in 0..cw {
            let (x0, x1) = (start(cx, w, cw), start(cx + 1, w, cw));
            let (y0, y1) = (start(cy, h, ch), start(cy + 1, h, ch));
            let (nx, ny) = ((x1 - x0).max(1), (y1 - y0).max(1));
            // Inside the cell only: an empty cell past the map's last texel (maps
            // smaller than MASS_CELLS have some) must not count that texel again.
            let at = |i: usize, j: usize| {
                let (x, y) = (x0 + i, y0 + j);
                if x < x1 && y < y1 {
                    fine[y * w + x]
                } else {
                    0.0
                }
            };
            let mut mass = 0.0f64;
            for j in 0..ny {
                for i in 0..nx {
                    mass += at(i, j) as f64;
                }
            }
            masses.push(mass);
            cells.push(Cell { x0, y0, nx, ny, light: Distribution2D::new(nx, ny, at) });
        }
    }
    let dirs = (0..cw * ch).map(|c| grid_centre(c, cw, ch)).collect();
    (masses, dirs, cells)
}

fn grid_centre(k: usize, w: usize, h: usize) -> Vec3A {
    latlong_dir(Vec2::new(((k % w) as f32 + 0.5) / w as f32, ((k / w) as f32 + 0.5) / h as f32))
}

/// `EnvMap::upper_mass`: for each normal of `MASS_GRID`, the share of the cells' light
/// whose centre lies above that normal's horizon.
fn upper_mass(cells: &[f64], dirs: &[Vec3A]) -> Vec<f32> {
    let total: f64 = cells.iter().sum();
    if total <= 0.0 {
        return Vec::new();
    }
    let (gw, gh) = MASS_GRID;
    (0..gw * gh)
        .map(|k| {
            let n = grid_centre(k, gw, gh);
            let above: f64 = dirs.iter().zip(cells).filter(|(d, _)| d.dot(n) > 0.0).map(|(_, &m)| m).sum();
            (above / total) as f32
        })
        .collect()
}

/// `EnvMap::product`: for each normal of `MASS_GRID`, the cells weighted by their light
/// times the cosine of their centre to that normal. The cosine varies inside a cell and
/// inside a normal's bin, so the product is approximate where it matters least; the
/// density used is the exact one of this procedure, and the cosine strategy (always at
/// least a tenth of the samples) covers directions the table gives no weight.
fn product_table(cells: &[f64], dirs: &[Vec3A]) -> Vec<Distribution1D> {
    let (gw, gh) = MASS_GRID;
    (0..gw * gh)
        .map(|k| {
            let n = grid_centre(k, gw, gh);
            Distribution1D::new(
                dirs.iter().zip(cells).map(|(d, &m)| (m * (d.dot(n) + HORIZON_SLACK).max(0.0) as f64) as f32).collect(),
            )
        })
        .collect()
}

fn cosine_dir(u1: f32, u2: f32, local: impl Fn(f32, f32, f32) -> Vec3A) -> Vec3A {
    let r = u1.sqrt();
    let phi = 2.0 * PI * u2;
    local(r * phi.cos(), r * phi.sin(), (1.0 - u1).max(0.0).sqrt())
}

/// Replaces NaN and ±inf with 0 and clamps negatives (lossy HDR compression makes them)
/// to 0; returns how many values were not finite, for one warning per image.
pub fn sanitize(img: &mut HdrImage) -> usize {
    let mut bad = 0;
    for v in &mut img.data {
        if !v.is_finite() {
            *v = 0.0;
            bad += 1;
        } else if *v < 0.0 {
            *v = 0.0;
        }
    }
    bad
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dirs() -> Vec<Vec3A> {
        let mut rng = SampleRng::new(0, 1, 2, 3);
        (0..2000)
            .map(|_| {
                let z = 2.0 * rng.next_f32() - 1.0;
                let phi = 2.0 * PI * rng.next_f32();
                let r = (1.0 - z * z).sqrt();
                Vec3A::new(r * phi.cos(), z, r * phi.sin())
            })
            .collect()
    }

    #[test]
    fn mappings_round_trip() {
        for d in dirs() {
            let back = latlong_dir(latlong_uv(d));
            assert!((back - d).length() < 1e-4, "latlong {d} -> {back}");
            if d.z < 0.999 {
                let back = probe_dir(probe_uv(d));
                assert!((back - d).length() < 2e-3, "probe {d} -> {back}");
            }
        }
    }

    #[test]
    fn poles_seams_centre_and_rim_are_finite_and_continuous() {
        let mut img = HdrImage::new(8, 4);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = (i % 7) as f32;
        }
        for mapping in [Mapping::LatLong, Mapping::Probe] {
            let env = EnvMap::new(img.clone(), mapping, EnvSampler::Uniform);
            for d in [
                Vec3A::Y,
                -Vec3A::Y,
                Vec3A::Z,
                -Vec3A::Z,
                Vec3A::new(0.0, 1.0 + 1e-7, 0.0),
                Vec3A::new(1e-30, 0.0, 1.0),
            ] {
                assert!(env.radiance(d).is_finite(), "{mapping:?} {d}");
            }
            // Either side of the lat-long seam (dx = 0, dz > 0) is the same colour.
            let a = env.radiance(Vec3A::new(1e-4, 0.0, 1.0));
            let b = env.radiance(Vec3A::new(-1e-4, 0.0, 1.0));
            if mapping == Mapping::LatLong {
                assert!((a - b).length() < 0.05, "seam: {a} vs {b}");
            }
        }
    }

    fn sunny() -> HdrImage {
        // A dim sky with a sun 30,000 times brighter in one texel.
        let mut img = HdrImage::new(64, 32);
        for v in img.data.iter_mut() {
            *v = 0.5;
        }
        let i = (8 * 64 + 20) * 3;
        img.data[i..i + 3].copy_from_slice(&[15000.0, 14000.0, 12000.0]);
        img
    }

    /// A smooth sky, brighter towards a broad glow: histograms need a density that a
    /// uniform Monte Carlo estimate resolves (a one-texel sun it would not).
    fn glowing() -> HdrImage {
        let (w, h) = (64u32, 32u32);
        let mut img = HdrImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let d = latlong_dir(Vec2::new((x as f32 + 0.5) / w as f32, (y as f32 + 0.5) / h as f32));
                let g = 1.0 + 40.0 * d.dot(Vec3A::new(0.6, 0.6, 0.5).normalize()).max(0.0).powi(6);
                let i = ((y * w + x) * 3) as usize;
                img.data[i..i + 3].copy_from_slice(&[g, g, g]);
            }
        }
        img
    }

    #[test]
    fn sampler_pdfs_integrate_to_one_and_match_their_histograms() {
        let n = Vec3A::new(0.3, 0.8, -0.2).normalize();
        for sampler in [EnvSampler::Uniform, EnvSampler::Cosine, EnvSampler::Importance] {
            let env = EnvMap::new(glowing(), Mapping::LatLong, sampler);
            // ∫ pdf dω over the sphere, by uniform sphere sampling.
            let (mut total, count) = (0.0f64, 200_000);
            let mut rng = SampleRng::new(1, 2, 3, 4);
            for _ in 0..count {
                let z = 2.0 * rng.next_f32() - 1.0;
                let phi = 2.0 * PI * rng.next_f32();
                let r = (1.0 - z * z).max(0.0).sqrt();
                total += env.pdf(n, Vec3A::new(r * phi.cos(), r * phi.sin(), z)) as f64 * 4.0 * PI as f64;
            }
            let integral = total / count as f64;
            assert!((integral - 1.0).abs() < 0.03, "{sampler:?}: ∫pdf = {integral}");
            // Histogram of sampled cos θ against the pdf's prediction, in 4 bins.
            let mut bins = [0u32; 4];
            let mut predicted = [0.0f64; 4];
            let mut rng = SampleRng::new(5, 6, 7, 8);
            let samples = 100_000;
            for _ in 0..samples {
                if let Some((wi, _)) = env.sample(n, &mut rng) {
                    bins[((n.dot(wi) * 4.0) as usize).min(3)] += 1;
                }
            }
            let mut rng = SampleRng::new(9, 9, 9, 9);
            for _ in 0..count {
                let z = 2.0 * rng.next_f32() - 1.0;
                let phi = 2.0 * PI * rng.next_f32();
                let r = (1.0 - z * z).max(0.0).sqrt();
                let w = Vec3A::new(r * phi.cos(), r * phi.sin(), z);
                let c = n.dot(w);
                if c > 0.0 {
                    predicted[((c * 4.0) as usize).min(3)] += env.pdf(n, w) as f64 * 4.0 * PI as f64 / count as f64;
                }
            }
            for k in 0..4 {
                let got = bins[k] as f64 / samples as f64;
                assert!((got - predicted[k]).abs() < 0.02, "{sampler:?} bin {k}: {got} vs {}", predicted[k]);
            }
        }
    }

    #[test]
    fn samplers_agree_on_irradiance() {
        // E(n) = ∫ L cos dω, estimated by each sampler, must agree.
        let n = Vec3A::new(0.2, 0.9, 0.3).normalize();
        let mut est = Vec::new();
        for sampler in [EnvSampler::Uniform, EnvSampler::Cosine, EnvSampler::Importance] {
            let env = EnvMap::new(sunny(), Mapping::LatLong, sampler);
            let mut sum = 0.0f64;
            let count = 400_000;
            for i in 0..count {
                let mut rng = SampleRng::new(3, i, 0, 0);
                if let Some((wi, w)) = env.sample(n, &mut rng) {
                    sum += (luminance(w) * n.dot(wi)) as f64;
                }
            }
            est.push(sum / count as f64);
        }
        for e in &est[1..] {
            assert!((e / est[2] - 1.0).abs() < 0.1, "{est:?}");
        }
    }

    #[test]
    fn sanitize_counts_and_clears() {
        let mut img = HdrImage { width: 2, height: 1, data: vec![f32::NAN, -1.0, 2.0, f32::INFINITY, 0.5, -0.0] };
        assert_eq!(sanitize(&mut img), 2);
        assert_eq!(img.data, vec![0.0, 0.0, 2.0, 0.0, 0.5, 0.0]);
    }

    #[test]
    fn the_cosine_share_follows_the_light_above_the_horizon() {
        // All the light in the top quarter of the sky (around +y).
        let (w, h) = (64u32, 32u32);
        let data = (0..w * h).flat_map(|i| if i / w < h / 4 { [10.0f32; 3] } else { [0.0; 3] }).collect();
        let env = EnvMap::new(HdrImage { width: w, height: h, data }, Mapping::LatLong, EnvSampler::Importance);
        let share = |n: Vec3A| env.cosine_share(normal_bin(n));
        assert!((share(Vec3A::Y) - 0.1).abs() < 1e-6, "facing the light: {}", share(Vec3A::Y));
        assert!((share(-Vec3A::Y) - 0.9).abs() < 1e-6, "facing away: {}", share(-Vec3A::Y));
        let side = share(Vec3A::X);
        assert!(side > 0.4 && side < 0.6, "on the horizon: {side}");
        // Whatever the share, the density integrates to one over the sphere.
        for n in [Vec3A::Y, Vec3A::X, Vec3A::new(0.3, -0.5, 0.8).normalize()] {
            let total: f32 = dirs().iter().map(|&d| env.pdf(n, d)).sum::<f32>() * 4.0 * PI / dirs().len() as f32;
            assert!((total - 1.0).abs() < 0.15, "∫ pdf = {total} at {n}");
        }
    }

    #[test]
    fn small_maps_sample_by_the_density_they_report() {
        // Maps smaller than MASS_CELLS leave cells empty; one past the last texel once
        // counted that texel again, and a 16×8 map's density integrated to 0.77.
        for (w, h) in [(16u32, 8u32), (5, 3), (64, 32)] {
            let mut img = HdrImage::new(w, h);
            img.data.fill(1.0);
            let env = EnvMap::new(img, Mapping::LatLong, EnvSampler::Importance);
            for n in [Vec3A::Z, Vec3A::new(0.3, 0.8, -0.2).normalize(), Vec3A::Y] {
                // ∫ pdf dω by a lat-long grid, and the estimate of ∫ L cos dω = π.
                let (gw, gh) = (512usize, 256usize);
                let mut integral = 0.0f64;
                for j in 0..gh {
                    for i in 0..gw {
                        let uv = Vec2::new((i as f32 + 0.5) / gw as f32, (j as f32 + 0.5) / gh as f32);
                        let jacobian = 2.0 * PI * PI * (uv.y * PI).sin();
                        integral += f64::from(env.pdf(n, latlong_dir(uv)) * jacobian) / (gw * gh) as f64;
                    }
                }
                assert!((integral - 1.0).abs() < 0.01, "{w}x{h} at {n}: ∫pdf = {integral}");
                let mut rng = SampleRng::new(5, 6, 7, 8);
                let count = 100_000;
                let mut sum = 0.0f64;
                for _ in 0..count {
                    if let Some((wi, v)) = env.sample(n, &mut rng) {
                        sum += f64::from(v.x * n.dot(wi));
                    }
                }
                let e = sum / count as f64;
                assert!((e / f64::from(PI) - 1.0).abs() < 0.02, "{w}x{h} at {n}: E[L cos / p] = {e}");
            }
        }
    }
}
