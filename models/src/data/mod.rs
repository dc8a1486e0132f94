//! Training data: the rigs manifest, the family-held-out dev split, the dataset builder and its
//! compact on-disk cache, augmentation and family-balanced batching.

pub mod augment;
// `builder` joins once rig import and normalisation land on main.
// pub mod builder;
pub mod manifest;
pub mod split;
// pub mod store;

pub use manifest::{ManifestEntry, read_manifest};

/// Errors of the data layer.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The manifest is malformed.
    #[error("manifest line {line}: {reason}")]
    Manifest {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// The cached dataset is malformed or from another version.
    #[error("dataset cache {path}: {reason}")]
    Cache {
        /// The cache file.
        path: String,
        /// What is wrong.
        reason: String,
    },
}
