//! Durable writes, below the data folder and the tile logs that both make them: a file
//! replaced whole or not at all, and a folder's entries made to survive a power loss.

use anyhow::{Context, Result};
use std::fs::File;
use std::io::Write;
use std::path::Path;

/// Prefix of the temporary files `write_durable` creates beside their target (what the
/// data folder removes at start, when a crash left one).
pub const TEMP_PREFIX: &str = ".tmp-";

/// Writes `bytes` so that `path` either keeps its old content or has all of the new,
/// and the new content is on disk when this returns: a temporary file beside it is
/// written and fsynced, renamed over `path`, and the folder is fsynced (the rename
/// itself is durable only then).
pub fn write_durable(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().context("a path without a folder")?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut tmp = tempfile::Builder::new()
        .prefix(TEMP_PREFIX)
        .tempfile_in(dir)
        .with_context(|| format!("cannot create a temporary file in {}", dir.display()))?;
    tmp.write_all(bytes).with_context(|| format!("cannot write {}", tmp.path().display()))?;
    tmp.as_file().sync_all().with_context(|| format!("cannot sync {}", tmp.path().display()))?;
    tmp.persist(path).with_context(|| format!("cannot move a file into place at {}", path.display()))?;
    sync_dir(dir)
}

/// Makes a folder's entries (a rename, a new file) durable.
pub fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir).and_then(|d| d.sync_all()).with_context(|| format!("cannot sync the folder {}", dir.display()))
}
