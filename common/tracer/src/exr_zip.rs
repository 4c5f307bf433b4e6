//! OpenEXR's ZIP compression of one scan-line block, with a faster deflate than exr's.
//!
//! exr compresses ZIP blocks with miniz_oxide at a fixed level 4, and on small HDR renders
//! that was the largest cost after the render itself. The transform before the deflate is
//! OpenEXR's (ImfZip.cpp): the block's bytes split into even and odd halves, then each
//! byte replaced by its difference from the one before, plus 128. exr keeps its own copy
//! private, so it is written out here; exr still writes the header, the offset table and
//! the chunks, and reads the files back in the tests.

use flate2::{Compress, Compression, FlushCompress, Status};

/// The deflate level: see BENCHMARKS.md ("The small HDR scenes") for size against time.
pub const LEVEL: u32 = 2;

/// Compresses blocks one after another with one deflate stream, reset between blocks
/// (setting a stream up, its window and hash tables, cost an eighth of the deflate on
/// 16-line blocks of an 800-pixel image), and the same two scratch buffers.
pub struct BlockCompressor {
    z: Compress,
    split: Vec<u8>,
    delta: Vec<u8>,
}

impl BlockCompressor {
    pub fn new(level: u32) -> BlockCompressor {
        BlockCompressor { z: Compress::new(Compression::new(level), true), split: Vec::new(), delta: Vec::new() }
    }

    /// A block's samples (line by line, and within a line each channel's row in the
    /// header's order) as the block's stored bytes: compressed, or the samples'
    /// little-endian bytes as they are when compressing would not make them smaller (the
    /// rule every OpenEXR reader expects). The bytes do not depend on the blocks before.
    pub fn compress(&mut self, samples: &[f32]) -> Vec<u8> {
        let n = samples.len() * 4;
        // Sample j's little-endian bytes are the file's bytes 4j..4j+4: the even ones (0
        // and 2) go to the first half, at 2j and 2j+1, the odd ones to the second half.
        let split = &mut self.split;
        split.resize(n, 0);
        let (even, odd) = split.split_at_mut(n / 2);
        for ((s, e), o) in samples.iter().zip(even.chunks_exact_mut(2)).zip(odd.chunks_exact_mut(2)) {
            let b = s.to_le_bytes();
            e.copy_from_slice(&[b[0], b[2]]);
            o.copy_from_slice(&[b[1], b[3]]);
        }
        // Each byte as its difference from the one before, plus 128 (into another buffer,
        // so that the loop has no carried dependency and vectorises).
        let delta = &mut self.delta;
        delta.resize(n, 0);
        if let Some(first) = split.first() {
            delta[0] = *first;
        }
        for (d, w) in delta.iter_mut().skip(1).zip(split.windows(2)) {
            *d = w[1].wrapping_sub(w[0]).wrapping_add(128);
        }
        // One call into a buffer of zlib's bound for n bytes (compressBound), with no copy
        // through a writer's buffer. Should the stream not end there after all, the block
        // is stored as it is, which is always valid.
        let mut packed = Vec::with_capacity(n + (n >> 12) + (n >> 14) + (n >> 25) + 13);
        self.z.reset();
        let ended = matches!(self.z.compress_vec(delta, &mut packed, FlushCompress::Finish), Ok(Status::StreamEnd));
        if ended && packed.len() < n {
            packed
        } else {
            samples.iter().flat_map(|s| s.to_le_bytes()).collect()
        }
    }
}
