//! A job's finished outputs as one tar (`GET /api/v1/jobs/{id}/outputs`), written on a
//! blocking thread into a bounded channel as the client reads it: a few buffers of
//! memory whatever the images' size, and a slow client only holds its own thread back.
//! Uncompressed: EXR and PNG are compressed already.

use axum::body::Bytes;
use std::io::Write;
use std::path::PathBuf;
use std::pin::Pin;
use std::task::{Context, Poll};

/// The buffer a chunk of the archive is sent in, and how many may wait for the client.
const CHUNK: usize = 256 << 10;
const CHUNKS_AHEAD: usize = 4;

type Chunk = Result<Bytes, std::io::Error>;

/// The tar of `files` (each its name in the archive and its path on disk), under the
/// folder `folder`, as a response body.
pub fn tar_body(folder: String, files: Vec<(String, PathBuf)>) -> axum::body::Body {
    let (tx, rx) = tokio::sync::mpsc::channel(CHUNKS_AHEAD);
    tokio::task::spawn_blocking(move || {
        let failed = tx.clone();
        let mut tar = tar::Builder::new(ChannelWriter { tx, buf: Vec::with_capacity(CHUNK) });
        let written = files
            .iter()
            .try_for_each(|(name, path)| tar.append_path_with_name(path, format!("{folder}/{name}")))
            .and_then(|()| tar.into_inner())
            .and_then(|mut w| w.flush());
        if let Err(e) = written {
            // The client sees a body cut short, not an archive that looks whole.
            tracing::warn!("an outputs archive was cut short: {e}");
            let _ = failed.blocking_send(Err(e));
        }
    });
    axum::body::Body::new(ChannelBody { rx })
}

/// Bytes into the channel, a chunk at a time; a client gone is a broken pipe.
struct ChannelWriter {
    tx: tokio::sync::mpsc::Sender<Chunk>,
    buf: Vec<u8>,
}

impl ChannelWriter {
    fn send(&mut self) -> std::io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let chunk = Bytes::from(std::mem::replace(&mut self.buf, Vec::with_capacity(CHUNK)));
        self.tx.blocking_send(Ok(chunk)).map_err(|_| std::io::Error::from(std::io::ErrorKind::BrokenPipe))
    }
}

impl Write for ChannelWriter {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(data);
        if self.buf.len() >= CHUNK {
            self.send()?;
        }
        Ok(data.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.send()
    }
}

struct ChannelBody {
    rx: tokio::sync::mpsc::Receiver<Chunk>,
}

impl http_body::Body for ChannelBody {
    type Data = Bytes;
    type Error = std::io::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Bytes>, Self::Error>>> {
        self.rx.poll_recv(cx).map(|c| c.map(|c| c.map(http_body::Frame::data)))
    }
}
