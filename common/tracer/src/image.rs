//! HDR image buffers and their files: EXR (float RGB, ZIP — lossless) in and out, and
//! 8-bit PNG/PPM out. Which files a camera writes is decided by its ImageName.

use exr::math::Vec2;
use std::path::{Path, PathBuf};

/// One more channel of an EXR (`HdrImage::encode_exr_with`): its name and a value a
/// pixel, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct ExrChannel {
    pub name: String,
    pub values: Vec<f32>,
}

/// Linear RGB, row-major from the top-left, three f32 per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct HdrImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{}: {message}", path.display())]
    Io { path: PathBuf, message: String },
    #[error("cannot encode {format}: {message}")]
    Encode { format: &'static str, message: String },
}

fn encode_err(format: &'static str) -> impl FnOnce(String) -> ImageError {
    move |message| ImageError::Encode { format, message }
}

fn io_err(path: &Path, message: impl std::fmt::Display) -> ImageError {
    ImageError::Io { path: path.to_path_buf(), message: message.to_string() }
}

impl HdrImage {
    pub fn new(width: u32, height: u32) -> Self {
        HdrImage { width, height, data: vec![0.0; width as usize * height as usize * 3] }
    }

    pub fn pixel(&self, x: u32, y: u32) -> [f32; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// The image as EXR bytes: float RGB, ZIP (lossless).
    pub fn encode_exr(&self) -> Result<Vec<u8>, ImageError> {
        self.encode_exr_at(crate::exr_zip::LEVEL)
    }

    /// `encode_exr` with the deflate at `level` (0–9; the benchmarks compare them).
    pub fn encode_exr_at(&self, level: u32) -> Result<Vec<u8>, ImageError> {
        use exr::block::chunk::{Chunk, CompressedBlock, CompressedScanLineBlock};
        use exr::block::writer::ChunksWriter;
        use exr::prelude::*;
        use rayon::prelude::*;
        let (w, h) = (self.width as usize, self.height as usize);
        if w == 0 || h == 0 {
            return Err(encode_err("EXR")(format!("the image is {w}x{h}: EXR has no empty images")));
        }
        // The header exr's own writer gives this layer. Increasing line order makes the
        // file's bytes independent of how many threads compressed it.
        let channels = SpecificChannels::rgb(|_: Vec2<usize>| (0.0f32, 0.0f32, 0.0f32));
        let encoding =
            Encoding { compression: Compression::ZIP16, blocks: Blocks::ScanLines, line_order: LineOrder::Increasing };
        let layer = Layer::new((w, h), LayerAttributes::named("tessera"), encoding, channels);
        let headers = Image::from_layer(layer).write().infer_meta_data();
        let lines = Compression::ZIP16.scan_lines_per_block();
        // A block holds its lines one after another, and within a line each channel's row
        // in the header's (alphabetical) order: B, G, R.
        let row = w * 3;
        let blocks: Vec<Vec<u8>> = self
            .data
            .par_chunks(row * lines)
            .map_init(
                || (crate::exr_zip::BlockCompressor::new(level), Vec::new()),
                |(compressor, planar), block| {
                    planar.clear();
                    for line in block.chunks_exact(row) {
                        for c in [2, 1, 0] {
                            planar.extend(line.chunks_exact(3).map(|px| px[c]));
                        }
                    }
                    compressor.compress(planar)
                },
            )
            .collect();
        let mut out = std::io::Cursor::new(Vec::new());
        exr::block::writer::write_chunks_with(&mut out, headers, true, |_, writer| {
            for (i, pixels) in blocks.into_iter().enumerate() {
                let block = CompressedScanLineBlock { y_coordinate: (i * lines) as i32, compressed_pixels_le: pixels };
                writer.write_chunk(i, Chunk { layer_index: 0, compressed_block: CompressedBlock::ScanLine(block) })?;
            }
            Ok(())
        })
        .map_err(|e| encode_err("EXR")(e.to_string()))?;
        Ok(out.into_inner())
    }

    /// The image as EXR bytes with more channels beside R, G and B (render passes, named
    /// `layer.channel`): one part, float, ZIP, every channel a value a pixel. The
    /// beauty-only file is `encode_exr`'s, unchanged.
    pub fn encode_exr_with(&self, extra: &[ExrChannel]) -> Result<Vec<u8>, ImageError> {
        use exr::block::chunk::{Chunk, CompressedBlock, CompressedScanLineBlock};
        use exr::block::writer::ChunksWriter;
        use exr::meta::attribute::{ChannelDescription, SampleType};
        use exr::meta::header::Header;
        use exr::prelude::*;
        use rayon::prelude::*;
        let (w, h) = (self.width as usize, self.height as usize);
        if w == 0 || h == 0 {
            return Err(encode_err("EXR")(format!("the image is {w}x{h}: EXR has no empty images")));
        }
        // Every channel as a plane, in the header's order (sorted by name, as EXR wants).
        let beauty: Vec<(String, Vec<f32>)> = ["R", "G", "B"]
            .iter()
            .enumerate()
            .map(|(c, n)| (n.to_string(), self.data.chunks_exact(3).map(|px| px[c]).collect()))
            .collect();
        let mut planes: Vec<(&str, &[f32])> = beauty.iter().map(|(n, v)| (n.as_str(), v.as_slice())).collect();
        for c in extra {
            if c.values.len() != w * h {
                return Err(encode_err("EXR")(format!("channel {} has {} values for {w}x{h}", c.name, c.values.len())));
            }
            planes.push((&c.name, &c.values));
        }
        planes.sort_by(|a, b| a.0.cmp(b.0));
        if planes.windows(2).any(|p| p[0].0 == p[1].0) {
            return Err(encode_err("EXR")("a channel name is given twice".into()));
        }
        let names = planes.iter().map(|(n, _)| {
            Text::new_or_none(*n).ok_or_else(|| encode_err("EXR")(format!("`{n}` cannot name an EXR channel")))
        });
        let channels = names
            .map(|n| Ok(ChannelDescription::named(n?, SampleType::F32)))
            .collect::<std::result::Result<SmallVec<[ChannelDescription; 5]>, ImageError>>()?;
        let mut header = Header::new(Text::from("tessera"), (w, h), channels).with_encoding(
            Compression::ZIP16,
            exr::meta::BlockDescription::ScanLines,
            LineOrder::Increasing,
        );
        // No part name (a single-part file needs none): Blender takes a part's name as
        // the layer of every `layer.channel` in it, and showed the passes as the
        // sub-layers of a layer `tessera` and the beauty as a pass of that name; without
        // it, the beauty is its Combined pass and albedo, normal, depth, spp its passes.
        header.own_attributes.layer_name = None;
        let lines = Compression::ZIP16.scan_lines_per_block();
        let blocks: Vec<Vec<u8>> = (0..h.div_ceil(lines))
            .into_par_iter()
            .map_init(
                || (crate::exr_zip::BlockCompressor::new(crate::exr_zip::LEVEL), Vec::new()),
                |(compressor, planar), b| {
                    planar.clear();
                    for y in b * lines..((b + 1) * lines).min(h) {
                        for (_, v) in &planes {
                            planar.extend_from_slice(&v[y * w..(y + 1) * w]);
                        }
                    }
                    compressor.compress(planar)
                },
            )
            .collect();
        let mut out = std::io::Cursor::new(Vec::new());
        exr::block::writer::write_chunks_with(&mut out, SmallVec::from_elem(header, 1), true, |_, writer| {
            for (i, pixels) in blocks.into_iter().enumerate() {
                let block = CompressedScanLineBlock { y_coordinate: (i * lines) as i32, compressed_pixels_le: pixels };
                writer.write_chunk(i, Chunk { layer_index: 0, compressed_block: CompressedBlock::ScanLine(block) })?;
            }
            Ok(())
        })
        .map_err(|e| encode_err("EXR")(e.to_string()))?;
        Ok(out.into_inner())
    }

    pub fn write_exr(&self, path: &Path) -> Result<(), ImageError> {
        let bytes = self.encode_exr().map_err(|e| io_err(path, e))?;
        std::fs::write(path, bytes).map_err(|e| io_err(path, e))
    }

    /// The image as a Radiance RGBE (.hdr) file's bytes (negative values clamp to 0).
    pub fn encode_hdr(&self) -> Result<Vec<u8>, ImageError> {
        let px: Vec<image::Rgb<f32>> =
            self.data.chunks_exact(3).map(|c| image::Rgb([c[0].max(0.0), c[1].max(0.0), c[2].max(0.0)])).collect();
        let mut out = Vec::new();
        image::codecs::hdr::HdrEncoder::new(&mut out)
            .encode(&px, self.width as usize, self.height as usize)
            .map_err(|e| encode_err("Radiance HDR")(e.to_string()))?;
        Ok(out)
    }

    /// Writes a Radiance RGBE (.hdr) file.
    pub fn write_hdr(&self, path: &Path) -> Result<(), ImageError> {
        let bytes = self.encode_hdr().map_err(|e| io_err(path, e))?;
        std::fs::write(path, bytes).map_err(|e| io_err(path, e))
    }

    pub fn write_hdr_file(&self, path: &Path) -> Result<(), ImageError> {
        if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("hdr")) {
            self.write_hdr(path)
        } else {
            self.write_exr(path)
        }
    }

    /// Reads an HDR image by its extension: Radiance `.hdr`, else EXR.
    pub fn read_hdr_file(path: &Path) -> Result<HdrImage, ImageError> {
        if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("hdr")) {
            let img =
                image::open(path).map_err(|e| io_err(path, format!("cannot read Radiance HDR: {e}")))?.to_rgb32f();
            return Ok(HdrImage { width: img.width(), height: img.height(), data: img.into_raw() });
        }
        Self::read_exr(path)
    }

    /// Reads the first RGB(A) layer of an EXR file as f32.
    pub fn read_exr(path: &Path) -> Result<HdrImage, ImageError> {
        let file = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
        match read_exr_rgb_blocks(std::io::BufReader::new(file)) {
            Ok(Some(img)) => Ok(img),
            Ok(None) => Self::read_exr_any_layout(path),
            Err(e) => Err(io_err(path, format!("cannot read EXR: {e}"))),
        }
    }

    /// `read_exr` through exr's image reader, for the files `read_exr_rgb_blocks` leaves.
    fn read_exr_any_layout(path: &Path) -> Result<HdrImage, ImageError> {
        use exr::prelude::*;
        let image = read()
            .no_deep_data()
            .largest_resolution_level()
            .rgba_channels(
                |res, _| HdrImage::new(res.width() as u32, res.height() as u32),
                |img: &mut HdrImage, pos, (r, g, b, _a): (f32, f32, f32, f32)| {
                    let i = (pos.y() * img.width as usize + pos.x()) * 3;
                    img.data[i] = r;
                    img.data[i + 1] = g;
                    img.data[i + 2] = b;
                },
            )
            .first_valid_layer()
            .all_attributes()
            .from_file(path)
            .map_err(|e| io_err(path, format!("cannot read EXR: {e}")))?;
        Ok(image.layer_data.channel_data.pixels)
    }
}

/// Named channels of an EXR's first layer (`layer.channel` names, as render passes are
/// written), each as f32 values in row order, with the layer's width and height. Every
/// channel of the layer is read (4 bytes a pixel each).
pub fn read_exr_channels(path: &Path, names: &[&str]) -> std::result::Result<(u32, u32, Vec<Vec<f32>>), ImageError> {
    use exr::prelude::*;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_file(path)
        .map_err(|e| io_err(path, format!("cannot read EXR: {e}")))?;
    let layer = image.layer_data;
    let Vec2(w, h) = layer.size;
    let planes = names
        .iter()
        .map(|name| {
            let ch = layer.channel_data.list.iter().find(|c| c.name == **name);
            ch.map(|c| c.sample_data.values_as_f32().collect())
                .ok_or_else(|| io_err(path, format!("the EXR has no channel {name}")))
        })
        .collect::<std::result::Result<Vec<Vec<f32>>, ImageError>>()?;
    Ok((w as u32, h as u32, planes))
}

/// The largest EXR we read, in pixels (16k × 8k, 1.5 GiB as float RGB): the file's header
/// says how large an image is, and a small file of ZIP blocks can claim a vast one.
pub const MAX_EXR_PIXELS: usize = 1 << 27;

/// An EXR file of one layer of scan lines, whose R, G and B channels are floats of either
/// width sampled at every pixel (every texture and environment map the course ships, and
/// every file we write), read block by block: the blocks decompress in parallel on the
/// caller's rayon pool, each straight into its rows of the image. `None` for any other
/// file, which exr's general reader then reads. That reader decompresses on a pool it
/// starts per file and hands the pixels over one closure call each; for a 2.7 MB map it
/// was most of a small scene's build.
fn read_exr_rgb_blocks(file: impl std::io::Read + std::io::Seek) -> Result<Option<HdrImage>, exr::error::Error> {
    use exr::block::chunk::Chunk;
    use exr::block::UncompressedBlock;
    use exr::error::Error;
    use exr::meta::attribute::SampleType;
    use rayon::prelude::*;
    let reader = exr::block::read(file, false)?;
    let meta = reader.meta_data().clone();
    for header in &meta.headers {
        if header.layer_size.area() > MAX_EXR_PIXELS {
            let Vec2(w, h) = header.layer_size;
            return Err(Error::Invalid(format!("{w}x{h} pixels, more than the {MAX_EXR_PIXELS} we read").into()));
        }
    }
    let [header] = meta.headers.as_slice() else { return Ok(None) };
    let channels = &header.channels.list;
    let find = |name: &str| channels.iter().position(|c| c.name == *name);
    let (Some(r), Some(g), Some(b)) = (find("R"), find("G"), find("B")) else { return Ok(None) };
    let floats = [r, g, b].iter().all(|&i| matches!(channels[i].sample_type, SampleType::F16 | SampleType::F32));
    let scan_lines = header.blocks == exr::meta::BlockDescription::ScanLines;
    if header.deep || !scan_lines || !floats || channels.iter().any(|c| c.sampling != Vec2(1, 1)) {
        return Ok(None);
    }
    // The channel index to its place in an RGB pixel.
    let slot = |channel: usize| [r, g, b].iter().position(|&i| i == channel);
    let Vec2(w, h) = header.layer_size;
    if w == 0 || h == 0 {
        return Ok(None);
    }
    let lines = header.compression.scan_lines_per_block();
    // Each block's chunk in its place: block i holds lines 16i.. (for ZIP16) of the image.
    let mut blocks: Vec<Option<Chunk>> = (0..h.div_ceil(lines)).map(|_| None).collect();
    for chunk in reader.all_chunks(false)? {
        let chunk = chunk?;
        let i = header.get_block_data_indices(&chunk.compressed_block)?.tile_index.y();
        match blocks.get_mut(i) {
            Some(place @ None) => *place = Some(chunk),
            Some(Some(_)) => return Err(Error::Invalid(format!("two blocks for lines {}..", i * lines).into())),
            None => return Err(Error::Invalid(format!("a block for lines {}.., past the image", i * lines).into())),
        }
    }
    let mut img = HdrImage::new(w as u32, h as u32);
    img.data.par_chunks_mut(lines * w * 3).zip(blocks).try_for_each(|(rows, chunk)| {
        // A block the file lacks stays black, as exr's general reader leaves it.
        let Some(chunk) = chunk else { return Ok(()) };
        let block = UncompressedBlock::decompress_chunk(chunk, &meta, false)?;
        let top = block.index.pixel_position.y();
        for line in block.lines(&header.channels) {
            let Some(c) = slot(line.location.channel) else { continue };
            let y = line.location.position.y() - top;
            let Some(row) = rows.get_mut(y * w * 3..(y + 1) * w * 3) else {
                return Err(Error::Invalid("a block's lines".into()));
            };
            let out = row.iter_mut().skip(c).step_by(3);
            if channels[line.location.channel].sample_type == SampleType::F32 {
                for (o, s) in out.zip(line.value.chunks_exact(4)) {
                    *o = f32::from_ne_bytes([s[0], s[1], s[2], s[3]]);
                }
            } else {
                for (o, s) in out.zip(line.value.chunks_exact(2)) {
                    *o = exr::prelude::f16::from_ne_bytes([s[0], s[1]]).to_f32();
                }
            }
        }
        Ok(())
    })?;
    Ok(Some(img))
}

/// An 8-bit RGB image.
#[derive(Debug, Clone, PartialEq)]
pub struct LdrImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl LdrImage {
    pub fn encode_png(&self) -> Result<Vec<u8>, ImageError> {
        let mut out = Vec::new();
        // Fast deflate: the files are a little larger, the encode several times quicker, and
        // a whole render of a small scene is otherwise dominated by it. The Sub filter
        // rather than the adaptive choice among all five: on scienceTree's image 1.4–1.6
        // against 2.1–2.4 ms, and a smaller file (195 against 198 KB).
        let enc = image::codecs::png::PngEncoder::new_with_quality(
            &mut out,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::Sub,
        );
        image::ImageEncoder::write_image(enc, &self.data, self.width, self.height, image::ExtendedColorType::Rgb8)
            .map_err(|e| encode_err("PNG")(e.to_string()))?;
        Ok(out)
    }

    /// The image as a binary PPM (P6) file's bytes.
    pub fn encode_ppm(&self) -> Vec<u8> {
        let mut b = format!("P6\n{} {}\n255\n", self.width, self.height).into_bytes();
        b.extend_from_slice(&self.data);
        b
    }

    pub fn write(&self, path: &Path) -> Result<(), ImageError> {
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        let bytes = if ext == "ppm" { self.encode_ppm() } else { self.encode_png().map_err(|e| io_err(path, e))? };
        std::fs::write(path, bytes).map_err(|e| io_err(path, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exr_round_trip_is_exact() {
        let mut img = HdrImage::new(5, 3);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = i as f32 * 0.37 + 1e-3;
        }
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.exr");
        img.write_exr(&p).unwrap();
        assert_eq!(HdrImage::read_exr(&p).unwrap(), img);
    }

    fn bits(img: &HdrImage) -> Vec<u32> {
        img.data.iter().map(|v| v.to_bits()).collect()
    }

    /// An image of `w`×`h` whose values come from `value(i)`, written and read back.
    fn round_trip(w: u32, h: u32, value: impl Fn(usize) -> f32) -> (HdrImage, HdrImage, Vec<u8>) {
        let mut img = HdrImage::new(w, h);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = value(i);
        }
        let bytes = img.encode_exr().unwrap();
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.exr");
        std::fs::write(&p, &bytes).unwrap();
        (img, HdrImage::read_exr(&p).unwrap(), bytes)
    }

    #[test]
    fn exr_blocks_of_every_kind_read_back_bit_for_bit() {
        // 37 lines: two full ZIP16 blocks and a short one; an odd width; NaN, infinities,
        // negatives, subnormals and -0 among smooth values.
        let special = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -2.5, 1e-40, -0.0];
        let (img, back, _) =
            round_trip(13, 37, |i| if i % 7 == 0 { special[i / 7 % 6] } else { (i as f32 * 0.01).sin() });
        assert_eq!((back.width, back.height), (13, 37));
        assert_eq!(bits(&back), bits(&img));
        // Noise does not compress: its blocks are stored as they are, and read back too.
        let mut rng = crate::sampling::SampleRng::new(7, 7, 7, 7);
        let noise: Vec<f32> =
            (0..64 * 40 * 3).map(|_| f32::from_bits((rng.next_f32() * u32::MAX as f32) as u32)).collect();
        let (img, back, bytes) = round_trip(64, 40, |i| noise[i]);
        assert!(bytes.len() > img.data.len() * 4, "stored, not compressed: {} bytes", bytes.len());
        assert_eq!(bits(&back), bits(&img));
    }

    #[test]
    fn an_empty_image_is_an_error_not_a_panic() {
        let e = HdrImage::new(0, 4).encode_exr().unwrap_err();
        assert!(e.to_string().contains("0x4"), "{e}");
    }

    #[test]
    fn exr_files_are_zip16_increasing_and_the_same_bytes_on_any_thread_count() {
        let value = |i: usize| (i as f32 * 0.37).cos() * 4.0;
        let (_, _, bytes) = round_trip(50, 70, value);
        let meta = exr::meta::MetaData::read_from_buffered(std::io::Cursor::new(&bytes), true).unwrap();
        let header = &meta.headers[0];
        assert_eq!(header.compression, exr::compression::Compression::ZIP16);
        assert_eq!(header.line_order, exr::meta::attribute::LineOrder::Increasing);
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let three = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        let (a, _, _) = round_trip(50, 70, value);
        assert_eq!(one.install(|| a.encode_exr().unwrap()), bytes);
        assert_eq!(three.install(|| a.encode_exr().unwrap()), bytes);
    }

    /// What the block reader makes of a file, and exr's general reader.
    fn both_readers(p: &Path) -> (Option<HdrImage>, HdrImage) {
        let file = std::io::BufReader::new(std::fs::File::open(p).unwrap());
        (read_exr_rgb_blocks(file).unwrap(), HdrImage::read_exr_any_layout(p).unwrap())
    }

    #[test]
    fn the_block_reader_reads_what_exrs_general_reader_reads() {
        use exr::prelude::*;
        let d = tempfile::tempdir().unwrap();
        // Odd sizes (a short last block for every compression), a data window away from
        // the origin, values of every sign and size.
        let (w, h) = (37, 41);
        let v =
            |p: Vec2<usize>, c: usize| ((p.x() * 7 + p.y() * 13 + c * 5) as f32 * 0.173).sin() * 3.0f32.powi(c as i32);
        let compressions = [
            Compression::Uncompressed,
            Compression::RLE,
            Compression::ZIP1,
            Compression::ZIP16,
            Compression::PIZ,
            Compression::PXR24,
        ];
        for (i, compression) in compressions.into_iter().enumerate() {
            let encoding = Encoding { compression, blocks: Blocks::ScanLines, line_order: LineOrder::Increasing };
            let mut attributes = LayerAttributes::named("x");
            attributes.layer_position = Vec2(-3, 5);
            let f32_rgb = d.path().join(format!("f32-{i}.exr"));
            let rgb = SpecificChannels::rgb(|p: Vec2<usize>| (v(p, 0), v(p, 1), v(p, 2)));
            Image::from_layer(Layer::new((w, h), attributes.clone(), encoding, rgb)).write().to_file(&f32_rgb).unwrap();
            let f16_rgba = d.path().join(format!("f16-{i}.exr"));
            let rgba = SpecificChannels::rgba(|p: Vec2<usize>| {
                (f16::from_f32(v(p, 0)), f16::from_f32(v(p, 1)), f16::from_f32(v(p, 2)), f16::from_f32(0.5))
            });
            Image::from_layer(Layer::new((w, h), attributes, encoding, rgba)).write().to_file(&f16_rgba).unwrap();
            for p in [f32_rgb, f16_rgba] {
                let (blocks, general) = both_readers(&p);
                let blocks = blocks.unwrap_or_else(|| panic!("{compression:?}: the block reader takes it"));
                assert_eq!((blocks.width, blocks.height), (w as u32, h as u32));
                assert_eq!(bits(&blocks), bits(&general), "{compression:?} {}", p.display());
                assert_eq!(bits(&HdrImage::read_exr(&p).unwrap()), bits(&general));
            }
        }
        // Tiles are left to exr's reader, through which read_exr still reads them.
        let tiles = Blocks::Tiles(Vec2(16, 16));
        let encoding = Encoding { compression: Compression::ZIP16, blocks: tiles, line_order: LineOrder::Increasing };
        let p = d.path().join("tiles.exr");
        let rgb = SpecificChannels::rgb(|p: Vec2<usize>| (v(p, 0), v(p, 1), v(p, 2)));
        Image::from_layer(Layer::new((w, h), LayerAttributes::named("x"), encoding, rgb)).write().to_file(&p).unwrap();
        let (blocks, general) = both_readers(&p);
        assert!(blocks.is_none());
        assert_eq!(bits(&HdrImage::read_exr(&p).unwrap()), bits(&general));
    }

    #[test]
    fn an_exr_claiming_more_pixels_than_we_read_is_refused_before_it_is_read() {
        let mut bytes = HdrImage::new(4, 4).encode_exr().unwrap();
        // The header's dataWindow (box2i: xmin, ymin, xmax, ymax) made 20001 × 20001.
        let at = bytes.windows(17).position(|w| w == b"dataWindow\0box2i\0").unwrap() + 17 + 4;
        bytes[at + 8..at + 16].copy_from_slice(&[20000i32.to_le_bytes(), 20000i32.to_le_bytes()].concat());
        // And its chunkCount (int) made to agree, as a crafted file's would.
        let at = bytes.windows(15).position(|w| w == b"chunkCount\0int\0").unwrap() + 15 + 4;
        bytes[at..at + 4].copy_from_slice(&((20001i32 + 15) / 16).to_le_bytes());
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("vast.exr");
        std::fs::write(&p, bytes).unwrap();
        let e = HdrImage::read_exr(&p).unwrap_err().to_string();
        assert!(e.contains("20001x20001 pixels, more than the 134217728 we read"), "{e}");
    }

    #[test]
    fn radiance_hdr_round_trip_within_rgbe_precision() {
        let mut img = HdrImage::new(4, 2);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = 0.01 * (i as f32 + 1.0).powi(3);
        }
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.hdr");
        img.write_hdr_file(&p).unwrap();
        let back = image::open(&p).unwrap().to_rgb32f();
        // RGBE shares one exponent per pixel: precision is relative to the brightest channel.
        for (pa, pb) in img.data.chunks_exact(3).zip(back.as_raw().chunks_exact(3)) {
            let m = pa.iter().fold(0.0f32, |x, &y| x.max(y));
            for (a, b) in pa.iter().zip(pb) {
                assert!((a - b).abs() <= m / 128.0, "{a} vs {b}");
            }
        }
    }
}
