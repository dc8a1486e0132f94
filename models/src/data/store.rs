//! The dataset cache on disk: the arrays in one safetensors file, everything else in a JSON file
//! beside it. The cache lives in a git-ignored folder and is rebuilt on demand.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use super::DataError;
use super::builder::{Dataset, RigRecord};
use crate::features::MESH_DIM;

/// Bumped whenever the builder's output changes meaning, so stale caches are rebuilt.
pub const CACHE_VERSION: u32 = 1;

/// The two files of a cache named `stem` in `dir`.
fn cache_paths(dir: &Path, stem: &str) -> (PathBuf, PathBuf) {
    (
        dir.join(format!("{stem}.json")),
        dir.join(format!("{stem}.safetensors")),
    )
}

fn cache_err(path: &Path, reason: impl std::fmt::Display) -> DataError {
    DataError::Cache {
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

/// The JSON half: the dataset without its arrays, plus the cache version and a key that says
/// which inputs built it.
#[derive(serde::Serialize, serde::Deserialize)]
struct Header {
    version: u32,
    key: String,
    dataset: Dataset,
}

/// Writes `ds` as the cache `stem` in `dir`; `key` identifies the inputs (manifest hash and
/// build options) so [`load`] can tell a stale cache.
pub fn save(ds: &Dataset, dir: &Path, stem: &str, key: &str) -> Result<(), DataError> {
    let (json_path, st_path) = cache_paths(dir, stem);
    std::fs::create_dir_all(dir).map_err(|source| DataError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    let mut tensors = HashMap::new();
    let mut skeleton = ds.clone();
    for (i, (r, s)) in ds.rigs.iter().zip(skeleton.rigs.iter_mut()).enumerate() {
        let j = r.rest.len();
        let flat = |rows: &[[f32; 3]]| rows.iter().flatten().copied().collect::<Vec<f32>>();
        let put = |t: candle_core::Result<Tensor>| t.map_err(|e| cache_err(&st_path, e));
        tensors.insert(
            format!("{i}.rest"),
            put(Tensor::from_vec(flat(&r.rest), (j, 3), &Device::Cpu))?,
        );
        let offsets: Vec<f32> = r.offsets.iter().flat_map(|f| flat(f)).collect();
        tensors.insert(
            format!("{i}.offsets"),
            put(Tensor::from_vec(
                offsets,
                (r.offsets.len(), j, 3),
                &Device::Cpu,
            ))?,
        );
        if let Some(m) = &r.mesh {
            let v: Vec<f32> = m.iter().flatten().copied().collect();
            tensors.insert(
                format!("{i}.mesh"),
                put(Tensor::from_vec(v, (j, MESH_DIM), &Device::Cpu))?,
            );
        }
        s.rest.clear();
        s.offsets.clear();
        s.mesh = s.mesh.as_ref().map(|_| Vec::new());
    }
    candle_core::safetensors::save(&tensors, &st_path).map_err(|e| cache_err(&st_path, e))?;
    let header = Header {
        version: CACHE_VERSION,
        key: key.to_string(),
        dataset: skeleton,
    };
    let text = serde_json::to_string(&header).map_err(|e| cache_err(&json_path, e))?;
    std::fs::write(&json_path, text).map_err(|source| DataError::Io {
        path: json_path.display().to_string(),
        source,
    })
}

/// Loads the cache `stem` from `dir` if it exists and was built from inputs with `key` by this
/// cache version; `Ok(None)` means it must be rebuilt.
pub fn load(dir: &Path, stem: &str, key: &str) -> Result<Option<Dataset>, DataError> {
    let (json_path, st_path) = cache_paths(dir, stem);
    let Ok(text) = std::fs::read_to_string(&json_path) else {
        return Ok(None);
    };
    let header: Header = match serde_json::from_str(&text) {
        Ok(h) => h,
        Err(_) => return Ok(None),
    };
    if header.version != CACHE_VERSION || header.key != key {
        return Ok(None);
    }
    let tensors = candle_core::safetensors::load(&st_path, &Device::Cpu)
        .map_err(|e| cache_err(&st_path, e))?;
    let mut ds = header.dataset;
    for (i, r) in ds.rigs.iter_mut().enumerate() {
        fill_rig(r, i, &tensors).map_err(|e| cache_err(&st_path, e))?;
    }
    Ok(Some(ds))
}

/// Restores the arrays of rig `i` from the loaded tensors.
fn fill_rig(r: &mut RigRecord, i: usize, t: &HashMap<String, Tensor>) -> Result<(), String> {
    let get = |name: &str| {
        t.get(&format!("{i}.{name}"))
            .ok_or_else(|| format!("missing tensor {i}.{name}"))
    };
    let triples = |x: &Tensor| -> Result<Vec<[f32; 3]>, String> {
        let v: Vec<f32> = x
            .flatten_all()
            .and_then(|x| x.to_vec1())
            .map_err(|e| e.to_string())?;
        Ok(v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
    };
    r.rest = triples(get("rest")?)?;
    let j = r.rest.len();
    if j != r.parents.len() {
        return Err(format!(
            "rig {i}: {j} rest nodes but {} parents",
            r.parents.len()
        ));
    }
    let all = triples(get("offsets")?)?;
    if j == 0 || all.len() % j != 0 {
        return Err(format!(
            "rig {i}: offsets do not split into {j}-node frames"
        ));
    }
    r.offsets = all.chunks_exact(j).map(|c| c.to_vec()).collect();
    if r.mesh.is_some() {
        let v: Vec<f32> = get("mesh")?
            .flatten_all()
            .and_then(|x| x.to_vec1())
            .map_err(|e| e.to_string())?;
        r.mesh = Some(
            v.chunks_exact(MESH_DIM)
                .map(|c| {
                    let mut a = [0.0; MESH_DIM];
                    a.copy_from_slice(c);
                    a
                })
                .collect(),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::builder::{BuildReport, ClipSpan};
    use crate::data::split::Split;

    fn tiny() -> Dataset {
        Dataset {
            rigs: vec![RigRecord {
                path: "a.glb".into(),
                family: "f".into(),
                lineage: "l".into(),
                split: Split::Train,
                parents: vec![None, Some(0)],
                rest: vec![[0.0, 0.1, 0.2], [0.3, 0.4, 0.5]],
                mesh: Some(vec![[0.5; MESH_DIM], [0.25; MESH_DIM]]),
                clips: vec![ClipSpan {
                    name: "walk".into(),
                    start: 0,
                    len: 2,
                }],
                offsets: vec![
                    vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
                    vec![[7.0; 3], [8.0; 3]],
                ],
                names: vec!["Hips".into(), "Spine".into()],
            }],
            sigma_p: 0.05,
            report: BuildReport::default(),
        }
    }

    #[test]
    fn round_trip_and_staleness() {
        let dir = tempfile::tempdir().unwrap();
        let ds = tiny();
        save(&ds, dir.path(), "ds", "k1").unwrap();
        let back = load(dir.path(), "ds", "k1").unwrap().expect("cache hit");
        assert_eq!(back, ds);
        assert!(
            load(dir.path(), "ds", "k2").unwrap().is_none(),
            "other key is stale"
        );
        assert!(load(dir.path(), "nope", "k1").unwrap().is_none());
    }
}
