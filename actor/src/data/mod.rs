//! The datasets behind the tactile tasks, and where they live on disk.
//!
//! `scripts/setup.sh` puts them under `.deps/data/` (from PyPI packages; see
//! `scripts/convert_data.py`); `TAP_DATA_DIR` points elsewhere.

pub mod mnist;

use std::path::PathBuf;

/// The data directory: `TAP_DATA_DIR`, else the repository's `.deps/data`.
pub fn data_dir() -> PathBuf {
    match std::env::var_os("TAP_DATA_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.deps/data"),
    }
}
