//! The rig store: content-addressed rigs in an LRU with a memory bound, persisted to a local
//! directory so a restart keeps them. On disk a rig is its source: the uploaded GLB bytes
//! (`<id>.glb`) or, for a structured rig, the built rig as JSON (`<id>.rig.json`). Loading
//! re-imports the source and checks that it still hashes to its id.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use models::pose_space::PreparedPoseRig;
use models::rig::Rig;
use models::rig::import::{ImportOptions, import_rig};
use models::rig::kinematics::validate_rig;

use crate::metrics::Metrics;
use crate::request::{Limits, RequestError};
use crate::worker::{Worker, WorkerError};

/// Why the store could not produce a rig.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The client's rig is invalid (corrupt file, over a limit, ...).
    #[error(transparent)]
    Request(#[from] RequestError),
    /// The model could not prepare the rig.
    #[error("preparing the rig: {0}")]
    Worker(#[from] WorkerError),
    /// Disk I/O failed.
    #[error("rig store I/O on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A persisted rig no longer loads (or no longer hashes to its id).
    #[error("persisted rig {id} is unreadable: {reason}")]
    Corrupt {
        /// The rig id.
        id: String,
        /// What failed.
        reason: String,
    },
    /// A blocking task failed to run.
    #[error("background task failed: {0}")]
    Task(String),
}

/// A rig ready for the model: the rig and the model's per-rig cache.
pub struct StoredRig {
    /// Content-addressed id.
    pub id: String,
    /// The rig.
    pub rig: Arc<Rig>,
    /// The model's per-rig cache.
    pub prepared: Arc<PreparedPoseRig>,
    /// Estimated memory use, bytes.
    pub bytes: usize,
}

/// A rig's persisted form.
#[derive(Clone, Debug)]
pub enum Source {
    /// GLB bytes, re-imported on load.
    Glb(Arc<[u8]>),
    /// A structured rig, stored as its JSON.
    Structured,
}

/// Where a lookup found its rig (for metrics).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Found {
    /// In memory.
    Memory,
    /// On disk, re-imported.
    Disk,
}

struct Lru {
    entries: HashMap<String, (Arc<StoredRig>, u64)>,
    bytes: usize,
    tick: u64,
}

/// The rig store.
pub struct RigStore {
    lru: Mutex<Lru>,
    mem_limit: usize,
    dir: Option<PathBuf>,
    disk_limit: u64,
    limits: Limits,
    worker: Worker,
    metrics: Arc<Metrics>,
}

impl RigStore {
    /// A store with a memory bound, optionally persisted under `dir` (created if missing).
    pub fn new(
        mem_limit: usize,
        dir: Option<PathBuf>,
        disk_limit: u64,
        limits: Limits,
        worker: Worker,
        metrics: Arc<Metrics>,
    ) -> Result<RigStore, StoreError> {
        if let Some(d) = &dir {
            std::fs::create_dir_all(d).map_err(|source| StoreError::Io {
                path: d.clone(),
                source,
            })?;
        }
        Ok(RigStore {
            lru: Mutex::new(Lru {
                entries: HashMap::new(),
                bytes: 0,
                tick: 0,
            }),
            mem_limit,
            dir,
            disk_limit,
            limits,
            worker,
            metrics,
        })
    }

    /// Looks a rig up by id: memory first, then disk. `field` names the request field for the
    /// NOT_FOUND error.
    pub async fn get(&self, field: &str, id: &str) -> Result<(Arc<StoredRig>, Found), StoreError> {
        if let Some(hit) = self.memory_get(id) {
            self.metrics.cache.with_label_values(&["memory_hit"]).inc();
            return Ok((hit, Found::Memory));
        }
        let Some((path, is_glb)) = self.persisted_path(id) else {
            self.metrics.cache.with_label_values(&["miss"]).inc();
            return Err(RequestError::RigNotFound {
                field: field.to_string(),
                id: id.to_string(),
            }
            .into());
        };
        let id_owned = id.to_string();
        let limits = self.limits.clone();
        let file = path.clone();
        let rig = match blocking(move || load_persisted(&path, is_glb, &id_owned, &limits)).await? {
            Ok(rig) => rig,
            Err(e @ StoreError::Corrupt { .. }) => {
                // A damaged file is as good as no file: drop it and let the client re-upload.
                tracing::warn!(error = %e, file = %file.display(), "dropping unreadable persisted rig");
                let _ = std::fs::remove_file(&file);
                remove_name_sidecar(&file);
                self.metrics.cache.with_label_values(&["miss"]).inc();
                return Err(RequestError::RigNotFound {
                    field: field.to_string(),
                    id: id.to_string(),
                }
                .into());
            }
            Err(e) => return Err(e),
        };
        self.metrics.cache.with_label_values(&["disk_hit"]).inc();
        let stored = self.admit(id.to_string(), rig).await?;
        Ok((stored, Found::Disk))
    }

    /// Imports GLB bytes (on a blocking thread) and stores the rig. `field` names the bytes'
    /// request field in errors.
    pub async fn put_glb(
        &self,
        field: &str,
        bytes: Arc<[u8]>,
        name: &str,
    ) -> Result<Arc<StoredRig>, StoreError> {
        let field_owned = field.to_string();
        let name = name.to_string();
        let limits = self.limits.clone();
        let b = bytes.clone();
        let rig = blocking(move || import_checked(&field_owned, &b, &name, &limits)).await??;
        self.put(rig, Source::Glb(bytes)).await
    }

    /// Stores a rig (already validated) and persists its source.
    pub async fn put(&self, rig: Rig, source: Source) -> Result<Arc<StoredRig>, StoreError> {
        let id = rig.content_id();
        if let Some(hit) = self.memory_get(&id) {
            self.metrics.cache.with_label_values(&["memory_hit"]).inc();
            return Ok(hit);
        }
        self.metrics.cache.with_label_values(&["insert"]).inc();
        if let Some(dir) = self.dir.clone() {
            let payload = match &source {
                Source::Glb(b) => Payload::Glb(b.clone(), rig.name.clone()),
                Source::Structured => Payload::Json(
                    serde_json::to_vec(&rig)
                        .map_err(|e| StoreError::Task(format!("serialising the rig: {e}")))?,
                ),
            };
            let id2 = id.clone();
            let limit = self.disk_limit;
            blocking(move || persist(&dir, &id2, payload, limit)).await??;
        }
        self.admit(id, rig).await
    }

    fn memory_get(&self, id: &str) -> Option<Arc<StoredRig>> {
        let mut lru = self.lru.lock().unwrap_or_else(|p| p.into_inner());
        lru.tick += 1;
        let tick = lru.tick;
        lru.entries.get_mut(id).map(|(rig, used)| {
            *used = tick;
            rig.clone()
        })
    }

    /// Prepares a rig on the model thread and inserts it into memory, evicting the least
    /// recently used rigs beyond the memory bound (the newest stays even if alone it is over).
    async fn admit(&self, id: String, rig: Rig) -> Result<Arc<StoredRig>, StoreError> {
        let rig = Arc::new(rig);
        let prepared = self.worker.prepare(rig.clone()).await?;
        let bytes = rig_bytes(&rig) + prepared.approx_bytes();
        let stored = Arc::new(StoredRig {
            id: id.clone(),
            rig,
            prepared,
            bytes,
        });
        let mut lru = self.lru.lock().unwrap_or_else(|p| p.into_inner());
        lru.tick += 1;
        let tick = lru.tick;
        if let Some((old, _)) = lru.entries.insert(id.clone(), (stored.clone(), tick)) {
            lru.bytes -= old.bytes;
        }
        lru.bytes += bytes;
        while lru.bytes > self.mem_limit && lru.entries.len() > 1 {
            let Some(victim) = lru
                .entries
                .iter()
                .filter(|(k, _)| **k != id)
                .min_by_key(|(_, (_, used))| *used)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            if let Some((old, _)) = lru.entries.remove(&victim) {
                lru.bytes -= old.bytes;
                self.metrics.cache.with_label_values(&["evict"]).inc();
            }
        }
        self.metrics.cache_bytes.set(lru.bytes as i64);
        self.metrics.cache_rigs.set(lru.entries.len() as i64);
        Ok(stored)
    }

    fn persisted_path(&self, id: &str) -> Option<(PathBuf, bool)> {
        // `id` was validated as 64 hex characters at the edge, so it is a safe file name.
        let dir = self.dir.as_ref()?;
        let glb = dir.join(format!("{id}.glb"));
        if glb.is_file() {
            return Some((glb, true));
        }
        let json = dir.join(format!("{id}.rig.json"));
        json.is_file().then_some((json, false))
    }
}

enum Payload {
    /// GLB bytes and the rig's display name (which the bytes cannot carry: it is the upload's
    /// `name`, not part of the file).
    Glb(Arc<[u8]>, String),
    Json(Vec<u8>),
}

/// Largest display-name sidecar read back (the edge caps names far below this).
const MAX_NAME_FILE_BYTES: u64 = 4096;

/// The sidecar file holding a persisted GLB rig's display name.
fn name_path(dir: &Path, id: &str) -> PathBuf {
    dir.join(format!("{id}.name"))
}

/// Imports GLB bytes and checks the rig against the server's limits.
fn import_checked(
    field: &str,
    bytes: &[u8],
    name: &str,
    limits: &Limits,
) -> Result<Rig, RequestError> {
    let name = if name.is_empty() { "rig" } else { name };
    let opts = ImportOptions {
        max_vertices: limits.max_vertices,
        // Clips are training data: serving never reads them, and they are not in the id.
        load_clips: false,
        ..ImportOptions::default()
    };
    let rig = import_rig(bytes, name, &opts)
        .map_err(|e| RequestError::invalid(field, format!("not a usable glTF rig: {e}")))?;
    check_rig(field, &rig, limits)?;
    Ok(rig)
}

/// Limits every rig must meet, whatever its source.
pub fn check_rig(field: &str, rig: &Rig, limits: &Limits) -> Result<(), RequestError> {
    validate_rig(rig).map_err(|e| RequestError::invalid(field, e.to_string()))?;
    if rig.nodes.is_empty() {
        return Err(RequestError::invalid(field, "the rig has no model nodes"));
    }
    let vertices = rig.mesh.as_ref().map_or(0, |m| m.positions.len());
    for (what, n, max) in [
        ("skin joints", rig.joints.len(), limits.max_joints),
        ("model nodes", rig.nodes.len(), limits.max_nodes),
        ("vertices", vertices, limits.max_vertices),
    ] {
        if n > max {
            return Err(RequestError::invalid(
                field,
                format!("{n} {what} is over the limit of {max}"),
            ));
        }
    }
    Ok(())
}

fn load_persisted(path: &Path, is_glb: bool, id: &str, limits: &Limits) -> Result<Rig, StoreError> {
    let bytes = std::fs::read(path).map_err(|source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let corrupt = |reason: String| StoreError::Corrupt {
        id: id.to_string(),
        reason,
    };
    let rig = if is_glb {
        // The display name is not part of the id or the file: it comes from the sidecar.
        let name = path
            .parent()
            .map(|dir| name_path(dir, id))
            .and_then(|p| read_small(&p, MAX_NAME_FILE_BYTES))
            .unwrap_or_else(|| "rig".to_string());
        import_checked("rig", &bytes, &name, limits).map_err(|e| corrupt(e.to_string()))?
    } else {
        serde_json::from_slice::<Rig>(&bytes).map_err(|e| corrupt(e.to_string()))?
    };
    let actual = rig.content_id();
    if actual != id {
        return Err(corrupt(format!("it now hashes to {actual}")));
    }
    Ok(rig)
}

/// A UTF-8 file of at most `max` bytes, or `None` (missing, too large or unreadable).
fn read_small(path: &Path, max: u64) -> Option<String> {
    let meta = std::fs::metadata(path).ok()?;
    if meta.len() > max {
        return None;
    }
    std::fs::read_to_string(path).ok()
}

fn persist(dir: &Path, id: &str, payload: Payload, disk_limit: u64) -> Result<(), StoreError> {
    let (name, bytes): (String, &[u8]) = match &payload {
        Payload::Glb(b, _) => (format!("{id}.glb"), b),
        Payload::Json(b) => (format!("{id}.rig.json"), b),
    };
    let path = dir.join(&name);
    if path.is_file() {
        return Ok(());
    }
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| StoreError::Io { path, source }
    };
    if let Payload::Glb(_, display) = &payload {
        // Before the rig file, so a rig on disk never lacks its name.
        let p = name_path(dir, id);
        std::fs::write(&p, display).map_err(io(&p))?;
    }
    // Write then rename, so a crash never leaves a half-written rig under its final name.
    // Unique per write: two uploads of the same rig may persist at the same time.
    static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.{}.{n}.tmp", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &path).map_err(io(&path))?;
    enforce_disk_limit(dir, &path, disk_limit).map_err(io(dir))
}

/// Removes the display-name sidecar of the persisted GLB rig at `rig_file`, if any.
fn remove_name_sidecar(rig_file: &Path) {
    if let Some(stem) = rig_file
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.strip_suffix(".glb"))
    {
        // A leftover sidecar is harmless (a few bytes, overwritten on the next upload).
        let _ = std::fs::remove_file(rig_file.with_file_name(format!("{stem}.name")));
    }
}

/// Deletes the oldest persisted rigs (by modification time) until the directory fits.
fn enforce_disk_limit(dir: &Path, keep: &Path, limit: u64) -> std::io::Result<()> {
    let mut files = Vec::new();
    let mut total = 0u64;
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let meta = entry.metadata()?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if !meta.is_file() || !(name.ends_with(".glb") || name.ends_with(".rig.json")) {
            continue;
        }
        total += meta.len();
        files.push((meta.modified()?, meta.len(), entry.path()));
    }
    files.sort();
    for (_, len, path) in files {
        if total <= limit {
            break;
        }
        if path == keep {
            continue;
        }
        std::fs::remove_file(&path)?;
        remove_name_sidecar(&path);
        total -= len;
    }
    Ok(())
}

/// A rough resident size of a rig (without the model's per-rig cache, which reports its own).
fn rig_bytes(rig: &Rig) -> usize {
    let joints = rig
        .joints
        .iter()
        .map(|j| std::mem::size_of_val(j) + j.name.len())
        .sum::<usize>();
    let mesh = rig.mesh.as_ref().map_or(0, |m| {
        m.positions.len() * 24
            + m.triangles.len() * 12
            + m.influences.offsets.len() * 4
            + m.influences.joints.len() * 6
    });
    let clips = rig
        .clips
        .iter()
        .map(|c| c.frames.iter().map(|f| f.len() * 12).sum::<usize>())
        .sum::<usize>();
    let source = rig.source_glb.as_ref().map_or(0, |b| b.len());
    joints + mesh + clips + source + std::mem::size_of::<Rig>()
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, StoreError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| StoreError::Task(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use models::pose_space::ModelLimits;
    use models::rig::procedural::{Creature, glb};

    fn limits() -> Limits {
        Limits::new(&Config::for_tests(), &ModelLimits::default())
    }

    /// A tiny deterministic generator (xorshift) so the corpus is reproducible.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next() % n.max(1) as u64) as usize
        }
    }

    /// Mutated and truncated GLBs never panic the import path: each is a rig or an
    /// INVALID_ARGUMENT naming the field.
    #[test]
    fn malformed_glbs_are_refused_without_panicking() {
        let good = glb(Creature::Biped, 0).unwrap();
        assert!(import_checked("glb", &good, "", &limits()).is_ok());
        let mut rng = Rng(0x5eed);
        let (mut ok, mut refused) = (0, 0);
        for case in 0..300 {
            let mut b = good.clone();
            match case % 3 {
                0 => b.truncate(rng.below(good.len())),
                1 => {
                    for _ in 0..1 + rng.below(16) {
                        let i = rng.below(b.len());
                        b[i] = rng.next() as u8;
                    }
                }
                _ => {
                    // Inside the JSON chunk, where the structure lives.
                    let json_len = u32::from_le_bytes([b[12], b[13], b[14], b[15]]) as usize;
                    for _ in 0..1 + rng.below(6) {
                        let i = 20 + rng.below(json_len);
                        b[i] = b"0123456789[]{}\",:-e."[rng.below(20)];
                    }
                }
            }
            let r = std::panic::catch_unwind(|| import_checked("glb", &b, "", &limits()));
            match r {
                Ok(Ok(_)) => ok += 1,
                Ok(Err(RequestError::Invalid { field, reason })) => {
                    assert_eq!(field, "glb");
                    assert!(!reason.is_empty());
                    refused += 1;
                }
                Ok(Err(e)) => panic!("case {case}: unexpected error {e}"),
                Err(_) => panic!("case {case}: the importer panicked"),
            }
        }
        assert!(refused > 100, "{ok} imported, {refused} refused");
    }

    #[test]
    fn disk_limit_evicts_the_oldest_files() {
        let dir = tempfile::tempdir().unwrap();
        for (i, name) in ["a.glb", "b.rig.json", "c.glb"].iter().enumerate() {
            std::fs::write(dir.path().join(name), vec![0u8; 100]).unwrap();
            // Distinct modification times, oldest first.
            let t =
                std::time::SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1000 + i as u64);
            let f = std::fs::File::options()
                .write(true)
                .open(dir.path().join(name))
                .unwrap();
            f.set_modified(t).unwrap();
        }
        std::fs::write(dir.path().join("notes.txt"), vec![0u8; 1000]).unwrap();
        enforce_disk_limit(dir.path(), &dir.path().join("a.glb"), 200).unwrap();
        let left: Vec<bool> = ["a.glb", "b.rig.json", "c.glb", "notes.txt"]
            .iter()
            .map(|n| dir.path().join(n).exists())
            .collect();
        // `a` is kept (just written), `b` is the oldest other file and goes.
        assert_eq!(left, [true, false, true, true]);
        // An evicted GLB takes its name sidecar with it.
        std::fs::write(dir.path().join("c.name"), b"c").unwrap();
        enforce_disk_limit(dir.path(), &dir.path().join("a.glb"), 100).unwrap();
        assert!(!dir.path().join("c.glb").exists());
        assert!(!dir.path().join("c.name").exists());
    }

    #[test]
    fn persisted_rigs_must_still_hash_to_their_id() {
        let dir = tempfile::tempdir().unwrap();
        let good = glb(Creature::Snake, 2).unwrap();
        let rig = import_checked("glb", &good, "", &limits()).unwrap();
        let id = rig.content_id();
        persist(
            dir.path(),
            &id,
            Payload::Glb(Arc::from(good.clone()), "my snake".into()),
            u64::MAX,
        )
        .unwrap();
        let path = dir.path().join(format!("{id}.glb"));
        let back = load_persisted(&path, true, &id, &limits()).unwrap();
        assert_eq!(back.content_id(), id);
        assert_eq!(back.name, "my snake", "the display name survives a reload");
        // Without its sidecar the rig still loads, under the default name.
        std::fs::remove_file(name_path(dir.path(), &id)).unwrap();
        assert_eq!(
            load_persisted(&path, true, &id, &limits()).unwrap().name,
            "rig"
        );
        // Another rig under this id is refused.
        let other = glb(Creature::Biped, 2).unwrap();
        std::fs::write(&path, &other).unwrap();
        assert!(matches!(
            load_persisted(&path, true, &id, &limits()),
            Err(StoreError::Corrupt { .. })
        ));
    }
}
