//! The datasets behind the tactile tasks, and where they live on disk.
//!
//! `scripts/setup.sh` puts them under `.deps/data/` (from PyPI packages; see
//! `scripts/convert_data.py`); `TAP_DATA_DIR` points elsewhere. Without either, the workplace's
//! `../shared/data` (the same files) is used.

pub mod mnist;

use std::path::PathBuf;

/// The data directory: `TAP_DATA_DIR`, else the repository's `.deps/data`, else
/// `../shared/data` beside the repository.
pub fn data_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("TAP_DATA_DIR") {
        return PathBuf::from(dir);
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let installed = root.join(".deps/data");
    let shared = root.join("../shared/data");
    if !installed.exists() && shared.exists() {
        return shared;
    }
    installed
}
