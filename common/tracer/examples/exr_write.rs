//! Time and size of writing EXR files: exr's own ZIP writer (miniz at level 4) against
//! `HdrImage::encode_exr_at` at each deflate level, on the images given; every file is
//! read back and checked against the image.
//!
//! Usage: cargo run --release -p tessera-common --example exr_write -- IMAGE.exr... [--runs N]

use std::time::Instant;
use tessera_tracer::image::HdrImage;

/// A named way of writing an image's EXR bytes.
type Writer = (String, Box<dyn Fn(&HdrImage) -> Vec<u8>>);

/// exr's high-level writer, as `encode_exr` was before `exr_zip`.
fn exr_own(img: &HdrImage) -> Vec<u8> {
    use exr::prelude::*;
    let (w, data) = (img.width as usize, &img.data);
    let channels = SpecificChannels::rgb(|p: Vec2<usize>| {
        let i = (p.y() * w + p.x()) * 3;
        (data[i], data[i + 1], data[i + 2])
    });
    let encoding =
        Encoding { compression: Compression::ZIP16, blocks: Blocks::ScanLines, line_order: LineOrder::Increasing };
    let layer = Layer::new((w, img.height as usize), LayerAttributes::named("tessera"), encoding, channels);
    let mut out = std::io::Cursor::new(Vec::new());
    Image::from_layer(layer).write().to_buffered(&mut out).expect("exr writes");
    out.into_inner()
}

fn main() -> anyhow::Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut runs = 9;
    if let Some(i) = args.iter().position(|a| a == "--runs") {
        runs = args.get(i + 1).and_then(|n| n.parse().ok()).ok_or_else(|| anyhow::anyhow!("--runs N"))?;
        args.drain(i..i + 2);
    }
    anyhow::ensure!(!args.is_empty(), "usage: exr_write IMAGE.exr... [--runs N]");
    let dir = tempfile::tempdir()?;
    for path in &args {
        let img = HdrImage::read_exr(std::path::Path::new(path))?;
        println!("{path}: {}x{}, {:.1} MB of floats", img.width, img.height, img.data.len() as f64 * 4e-6);
        let mut writers: Vec<Writer> = vec![("exr (miniz 4)".into(), Box::new(exr_own))];
        for level in [1, 2, 4, 6] {
            writers.push((
                format!("zlib-rs {level}"),
                Box::new(move |i: &HdrImage| i.encode_exr_at(level).expect("encodes")),
            ));
        }
        for (name, write) in &writers {
            let mut times = Vec::new();
            let mut bytes = Vec::new();
            for _ in 0..runs {
                let t = Instant::now();
                bytes = write(&img);
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            times.sort_by(f64::total_cmp);
            let file = dir.path().join("back.exr");
            std::fs::write(&file, &bytes)?;
            let back = HdrImage::read_exr(&file)?;
            anyhow::ensure!(back == img, "{name}: the file read back differs from the image");
            println!("  {name:>14}: median {:6.1} ms, {:.2} MB", times[times.len() / 2], bytes.len() as f64 * 1e-6);
        }
    }
    Ok(())
}
