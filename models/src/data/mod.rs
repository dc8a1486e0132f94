//! Training data: the rigs manifest, the family-held-out dev split, the dataset builder and its
//! compact on-disk cache, augmentation and family-balanced batching.

pub mod augment;
pub mod builder;
pub mod graft;
pub mod manifest;
pub mod mirror;
pub mod rigid;
pub mod split;
pub mod store;

pub use builder::{BuildOptions, BuildReport, Dataset, RigRecord, build_dataset};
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
    /// A procedural creature could not be made or imported (a bug, not a data problem).
    #[error("procedural creature {name}: {reason}")]
    Procedural {
        /// The creature's file name.
        name: String,
        /// What went wrong.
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

/// Revision of the dataset builder's output. Bump it whenever a change to import,
/// normalisation, features or the builder changes what a rig turns into, so caches written
/// before the change are rebuilt instead of reused.
pub const BUILDER_REVISION: u32 = 3;

/// Loads the dataset for `rigs_dir` from the cache in `cache_dir`, building (and caching) it
/// when the cache is missing, stale, or `rebuild` is set. The cache key covers the manifest's
/// bytes, the build options and [`BUILDER_REVISION`].
pub fn load_or_build(
    rigs_dir: &std::path::Path,
    cache_dir: &std::path::Path,
    opts: &BuildOptions,
    rebuild: bool,
) -> Result<Dataset, DataError> {
    use sha2::Digest;
    let manifest_path = rigs_dir.join("MANIFEST.tsv");
    let manifest = std::fs::read(&manifest_path).map_err(|source| DataError::Io {
        path: manifest_path.display().to_string(),
        source,
    })?;
    let mut h = sha2::Sha256::new();
    h.update(&manifest);
    // The key also names the builder's revision: a cache that an older builder wrote (other
    // import or normalisation code) must not be trained on as if it were current.
    h.update(format!("builder={BUILDER_REVISION} "));
    h.update(format!("fps={} static={}", opts.fps, opts.filter_static));
    // Only a non-default count enters the key, so caches built before the option stay valid.
    if opts.procedural_seeds > 0 {
        h.update(format!(" procedural={}", opts.procedural_seeds));
    }
    if opts.procedural_repertoire {
        h.update(" repertoire");
    }
    if opts.procedural_kinds != crate::rig::procedural::Creature::CLASSIC {
        let names: Vec<&str> = opts.procedural_kinds.iter().map(|k| k.name()).collect();
        h.update(format!(" kinds={}", names.join(",")));
    }
    if opts.draco_meshes {
        h.update(" draco");
    }
    let key = hex::encode(h.finalize());
    if !rebuild && let Some(ds) = store::load(cache_dir, "dataset", &key)? {
        return Ok(ds);
    }
    let entries = manifest::parse_manifest(&String::from_utf8_lossy(&manifest))?;
    let ds = build_dataset(rigs_dir, &entries, opts)?;
    store::save(&ds, cache_dir, "dataset", &key)?;
    Ok(ds)
}
