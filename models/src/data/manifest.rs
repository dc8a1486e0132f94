//! Reads `MANIFEST.tsv` of the shared rigs folder: one row per file, with its family and lineage.

use std::path::Path;

use super::DataError;

/// One row of the manifest: the columns the dataset needs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ManifestEntry {
    /// Path relative to the rigs folder.
    pub path: String,
    /// Source pack.
    pub pack: String,
    /// Skeleton family (`j<joints>_<topology hash>`): files that share a skeleton.
    pub family: String,
    /// Lineage: families whose joint-name sets overlap (the strict unit of a split).
    pub lineage: String,
    /// `animated`, `skeleton_only` or `unanimated`.
    pub folder: String,
    /// `character`, `prop` or `vehicle`.
    pub category: String,
}

/// Parses the manifest text; columns are found by their header names.
pub fn parse_manifest(text: &str) -> Result<Vec<ManifestEntry>, DataError> {
    let mut lines = text.lines().enumerate();
    let header: Vec<&str> =
        lines
            .next()
            .map(|(_, h)| h.split('\t').collect())
            .ok_or(DataError::Manifest {
                line: 1,
                reason: "empty manifest".into(),
            })?;
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or_else(|| DataError::Manifest {
                line: 1,
                reason: format!("no column {name:?}"),
            })
    };
    let idx = [
        col("path")?,
        col("pack")?,
        col("family")?,
        col("lineage")?,
        col("folder")?,
        col("category")?,
    ];
    let mut out = Vec::new();
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let cells: Vec<&str> = line.split('\t').collect();
        let get = |k: usize| {
            cells
                .get(idx[k])
                .map(|s| s.to_string())
                .ok_or_else(|| DataError::Manifest {
                    line: i + 1,
                    reason: format!("missing column {:?}", header[idx[k]]),
                })
        };
        out.push(ManifestEntry {
            path: get(0)?,
            pack: get(1)?,
            family: get(2)?,
            lineage: get(3)?,
            folder: get(4)?,
            category: get(5)?,
        });
    }
    Ok(out)
}

/// Reads and parses `<rigs_dir>/MANIFEST.tsv`.
pub fn read_manifest(rigs_dir: &Path) -> Result<Vec<ManifestEntry>, DataError> {
    let path = rigs_dir.join("MANIFEST.tsv");
    let text = std::fs::read_to_string(&path).map_err(|source| DataError::Io {
        path: path.display().to_string(),
        source,
    })?;
    parse_manifest(&text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_by_header_names() {
        let text = "path\tfamily\tpack\tfolder\tcategory\tlineage\n\
                    a/b.glb\tj02_x\tp\tanimated\tcharacter\tL_j02_x\n";
        let m = parse_manifest(text).unwrap();
        assert_eq!(m.len(), 1);
        assert_eq!(m[0].family, "j02_x");
        assert_eq!(m[0].lineage, "L_j02_x");
        assert_eq!(m[0].pack, "p");
    }

    #[test]
    fn missing_column_is_an_error() {
        let err = parse_manifest("path\tfamily\n").unwrap_err();
        assert!(err.to_string().contains("pack"), "{err}");
    }
}
