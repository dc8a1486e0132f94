//! Builds the training set from a folder of rigs: each rig's model nodes, normalised rest pose,
//! mesh features and per-clip frames as normalised offsets, after the root's horizontal motion
//! is removed and static clips are filtered out (DESIGN.md §2, paper supplement).

use std::path::Path;

use glam::Vec3;
use serde::{Deserialize, Serialize};

use super::split::{Split, split_of};
use super::{DataError, ManifestEntry};
use crate::features::{MESH_DIM, mesh_features};
use crate::rig::Rig;
use crate::rig::import::{ImportOptions, import_rig};
use crate::rig::normalize::{Normalizer, is_static_clip, remove_root_horizontal_motion};
use crate::rig::procedural::Creature;

/// How to build the dataset.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// Frames per second at which clips are sampled (10 by default, as in training).
    pub fps: f32,
    /// Drop clips that the paper's static-clip filter flags.
    pub filter_static: bool,
    /// Procedural creatures ([`crate::rig::procedural`]) added to the training split: this many
    /// seeds of every kind in `procedural_kinds`, each kind its own family. They widen the topologies training sees
    /// (many legs, wings) with the project's own data; σ_P stays that of the real rigs.
    pub procedural_seeds: u64,
    /// Give every procedural creature its whole repertoire of clips
    /// ([`crate::rig::procedural::repertoire`]: idle, run, jump, attack, death beside its
    /// cycle) rather than the cycle alone, so training sees whole-body moves on them.
    pub procedural_repertoire: bool,
    /// Which procedural creature kinds [`BuildOptions::procedural_seeds`] makes
    /// ([`Creature::CLASSIC`] by default).
    pub procedural_kinds: Vec<Creature>,
    /// Decode the meshes of Draco-compressed files (`KHR_draco_mesh_compression`). Off by
    /// default: every dev run, and every shipped model before session 26, was trained with
    /// those files skeleton-only (every joint a node, no mesh features), and the default keeps
    /// their commands reproducible.
    pub draco_meshes: bool,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            fps: 10.0,
            filter_static: true,
            procedural_seeds: 0,
            procedural_repertoire: false,
            procedural_kinds: Creature::CLASSIC.to_vec(),
            draco_meshes: false,
        }
    }
}

impl BuildOptions {
    /// The import options the builder reads every file with.
    ///
    /// Whatever scores a model against this dataset's ground truth must import the rigs with
    /// these too: a Draco file imported skeleton-only and the same file with its mesh decoded
    /// have different node sets and normalised frames (floor and scale come from the mesh's
    /// box when there is one), so their poses cannot be compared.
    pub fn import_options(&self) -> ImportOptions {
        ImportOptions {
            fps: self.fps,
            // A Draco stream that is off (the default) or does not decode still leaves good
            // training data: the skeleton and clips are never compressed.
            decode_draco: self.draco_meshes,
            skeleton_only_if_mesh_undecodable: true,
            ..ImportOptions::default()
        }
    }
}

/// One clip's frames inside [`RigRecord::offsets`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClipSpan {
    /// The clip's name.
    pub name: String,
    /// Index of its first frame.
    pub start: usize,
    /// Number of frames.
    pub len: usize,
}

/// One rig of the dataset, in the model's normalised frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RigRecord {
    /// Path of the file relative to the rigs folder.
    pub path: String,
    /// Skeleton family.
    pub family: String,
    /// Lineage (the split unit).
    pub lineage: String,
    /// Train or dev.
    pub split: Split,
    /// Parent of each model node (index into the node list).
    pub parents: Vec<Option<usize>>,
    /// Normalised rest positions of the nodes.
    pub rest: Vec<[f32; 3]>,
    /// Mesh features per node, or `None` for a skeleton-only rig.
    pub mesh: Option<Vec<[f32; MESH_DIM]>>,
    /// Clips kept after filtering.
    pub clips: Vec<ClipSpan>,
    /// Every kept frame as node offsets from rest, normalised frame (not yet divided by σ_P).
    pub offsets: Vec<Vec<[f32; 3]>>,
    /// The glTF name of each model node's joint (empty in caches from before names).
    #[serde(default)]
    pub names: Vec<String>,
}

impl RigRecord {
    /// This rig prepared for `model`: its node features, normalised with the stats of the
    /// model's card, with its rest pose and parents. Diagnostics use it to run a model on the
    /// cached dataset without re-importing the GLB.
    pub fn prepare(
        &self,
        model: &crate::net::weights::LoadedModel,
    ) -> Result<crate::net::PreparedRig, crate::net::NetError> {
        let rest: Vec<Vec3> = self.rest.iter().map(|p| Vec3::from_array(*p)).collect();
        let with_names = model.card.meta.name_features;
        let names = if with_names {
            self.name_features()
        } else {
            None
        };
        let feats = crate::features::model_features(
            &rest,
            &self.parents,
            self.mesh.as_deref(),
            names.as_deref(),
            with_names,
        )
        .iter()
        .map(|f| model.card.meta.normalise_features(f))
        .collect::<Result<Vec<_>, _>>()?;
        let cond =
            crate::net::RigCondition::new(&self.rest, &feats, &self.parents, model.model.device())?;
        model.model.prepare(&cond)
    }

    /// The [`crate::features::name_features`] of every node, or `None` when the record has no
    /// names.
    pub fn name_features(&self) -> Option<Vec<[f32; crate::features::NAME_DIM]>> {
        (self.names.len() == self.rest.len() && !self.names.is_empty()).then(|| {
            self.names
                .iter()
                .map(|n| crate::features::name_features(n))
                .collect()
        })
    }
}

/// What happened to each file and clip while building.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BuildReport {
    /// Files listed in the manifest.
    pub files: usize,
    /// Files imported.
    pub imported: usize,
    /// Files that failed to import, with the error.
    pub failed: Vec<(String, String)>,
    /// Files with no usable clips (unanimated, or every clip static).
    pub without_clips: usize,
    /// Clips kept.
    pub clips_kept: usize,
    /// Clips dropped by the static-clip filter.
    pub clips_static: usize,
    /// Frames kept.
    pub frames: usize,
}

/// The built dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dataset {
    /// Rigs with at least one kept clip.
    pub rigs: Vec<RigRecord>,
    /// σ_P: the mean offset length of any node from its rest position over the training split's
    /// frames (normalised units). Targets are offsets / σ_P.
    pub sigma_p: f32,
    /// The build log.
    pub report: BuildReport,
}

impl Dataset {
    /// The rigs of one split.
    pub fn split(&self, split: Split) -> impl Iterator<Item = &RigRecord> {
        self.rigs.iter().filter(move |r| r.split == split)
    }
}

/// Normalised node data of one imported rig, independent of its clips; shared by the dataset
/// builder, the facade and evaluation.
pub struct NormalisedRig {
    /// The normaliser from the rig's rest pose.
    pub normalizer: Normalizer,
    /// Normalised rest positions of the nodes.
    pub rest: Vec<Vec3>,
    /// Mesh features per node, when the rig has a mesh.
    pub mesh: Option<Vec<[f32; MESH_DIM]>>,
}

impl NormalisedRig {
    /// Normalises a rig's rest pose and computes its mesh features.
    pub fn new(rig: &Rig) -> NormalisedRig {
        let normalizer = Normalizer::from_rig(rig);
        let rest = rig
            .node_rest_positions()
            .into_iter()
            .map(|p| normalizer.to_model(p))
            .collect();
        let mesh = mesh_features(rig, |p| normalizer.to_model(p));
        NormalisedRig {
            normalizer,
            rest,
            mesh,
        }
    }
}

/// Turns a rig's clips into kept clip spans and normalised node offsets.
fn clip_offsets(
    rig: &Rig,
    norm: &NormalisedRig,
    opts: &BuildOptions,
    report: &mut BuildReport,
) -> (Vec<ClipSpan>, Vec<Vec<[f32; 3]>>) {
    let root = rig.node_parents.iter().position(Option::is_none);
    let mut spans = Vec::new();
    let mut offsets = Vec::new();
    for clip in &rig.clips {
        let mut frames: Vec<Vec<Vec3>> = clip
            .frames
            .iter()
            .map(|f| {
                rig.nodes
                    .iter()
                    .map(|&j| {
                        norm.normalizer
                            .to_model(f.get(j).copied().unwrap_or(Vec3::ZERO))
                    })
                    .collect()
            })
            .collect();
        // Frames all have one entry per node, so neither call can fail; a clip that somehow
        // did is dropped rather than trained on.
        if let Some(r) = root
            && remove_root_horizontal_motion(&mut frames, r, norm.rest[r]).is_err()
        {
            continue;
        }
        let is_static = is_static_clip(&frames).unwrap_or(true);
        if frames.is_empty() || (opts.filter_static && is_static) {
            report.clips_static += usize::from(!frames.is_empty());
            continue;
        }
        spans.push(ClipSpan {
            name: clip.name.clone(),
            start: offsets.len(),
            len: frames.len(),
        });
        for f in frames {
            offsets.push(
                f.iter()
                    .zip(&norm.rest)
                    .map(|(p, r)| (*p - *r).to_array())
                    .collect(),
            );
        }
    }
    (spans, offsets)
}

/// Builds the dataset from the files of `entries` under `rigs_dir`. Files that fail to import
/// are logged in the report and skipped; so are files without a usable clip.
pub fn build_dataset(
    rigs_dir: &Path,
    entries: &[ManifestEntry],
    opts: &BuildOptions,
) -> Result<Dataset, DataError> {
    let mut report = BuildReport {
        files: entries.len(),
        ..Default::default()
    };
    let import_opts = opts.import_options();
    let mut rigs = Vec::new();
    for entry in entries {
        let path = rigs_dir.join(&entry.path);
        let bytes = std::fs::read(&path).map_err(|source| DataError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let rig = match import_rig(&bytes, &entry.path, &import_opts) {
            Ok(rig) => rig,
            Err(e) => {
                tracing::warn!(file = %entry.path, error = %e, "skipping file");
                report.failed.push((entry.path.clone(), e.to_string()));
                continue;
            }
        };
        report.imported += 1;
        let norm = NormalisedRig::new(&rig);
        let (clips, offsets) = clip_offsets(&rig, &norm, opts, &mut report);
        if clips.is_empty() {
            report.without_clips += 1;
            continue;
        }
        report.clips_kept += clips.len();
        report.frames += offsets.len();
        rigs.push(RigRecord {
            path: entry.path.clone(),
            family: entry.family.clone(),
            lineage: entry.lineage.clone(),
            split: split_of(entry),
            parents: rig.node_parents.clone(),
            rest: norm.rest.iter().map(|p| p.to_array()).collect(),
            mesh: norm.mesh,
            clips,
            offsets,
            names: rig.node_names(),
        });
    }
    add_procedural(&mut rigs, opts, &import_opts, &mut report)?;
    let sigma_p = mean_offset_length(
        rigs.iter()
            .filter(|r| r.split == Split::Train && !r.family.starts_with(PROCEDURAL_FAMILY)),
    );
    Ok(Dataset {
        rigs,
        sigma_p,
        report,
    })
}

/// Family prefix of the procedural creatures ([`BuildOptions::procedural_seeds`]).
pub const PROCEDURAL_FAMILY: &str = "procedural/";

/// Adds `opts.procedural_seeds` seeds of every kind in `opts.procedural_kinds` to `rigs`
/// (training split), each exported to GLB and imported back, so they take the same path as
/// the real files.
fn add_procedural(
    rigs: &mut Vec<RigRecord>,
    opts: &BuildOptions,
    import_opts: &ImportOptions,
    report: &mut BuildReport,
) -> Result<(), DataError> {
    use crate::rig::procedural::{build, repertoire};
    for seed in 0..opts.procedural_seeds {
        for &kind in &opts.procedural_kinds {
            let path = format!("{PROCEDURAL_FAMILY}{}-{seed}.glb", kind.name());
            let fail = |reason: String| DataError::Procedural {
                name: path.clone(),
                reason,
            };
            let takes = if opts.procedural_repertoire {
                repertoire(kind, seed)
            } else {
                vec![build(kind, seed)]
            };
            // One GLB per clip (the exporter writes one clip), each imported like a real file;
            // the clips then join the first import, which holds the same rig.
            let mut rig: Option<crate::rig::Rig> = None;
            for take in &takes {
                let bytes = take.glb().map_err(|e| fail(e.to_string()))?;
                let imported =
                    import_rig(&bytes, &path, import_opts).map_err(|e| fail(e.to_string()))?;
                match rig.as_mut() {
                    None => rig = Some(imported),
                    Some(base) if base.node_parents == imported.node_parents => {
                        base.clips.extend(imported.clips);
                    }
                    Some(_) => return Err(fail("a repertoire clip changed the node set".into())),
                }
            }
            let Some(rig) = rig else { continue };
            let norm = NormalisedRig::new(&rig);
            let (clips, offsets) = clip_offsets(&rig, &norm, opts, report);
            if clips.is_empty() {
                continue;
            }
            report.clips_kept += clips.len();
            report.frames += offsets.len();
            let family = format!("{PROCEDURAL_FAMILY}{}", kind.name());
            rigs.push(RigRecord {
                path,
                lineage: family.clone(),
                family,
                split: Split::Train,
                parents: rig.node_parents.clone(),
                rest: norm.rest.iter().map(|p| p.to_array()).collect(),
                mesh: norm.mesh,
                clips,
                offsets,
                names: rig.node_names(),
            });
        }
    }
    Ok(())
}

/// Mean length of every node offset over every frame of `rigs` (σ_P); 1 when there are none.
pub fn mean_offset_length<'a>(rigs: impl Iterator<Item = &'a RigRecord>) -> f32 {
    let (mut sum, mut count) = (0f64, 0u64);
    for r in rigs {
        for f in &r.offsets {
            for o in f {
                sum += Vec3::from_array(*o).length() as f64;
                count += 1;
            }
        }
    }
    if count == 0 || sum <= 0.0 {
        1.0
    } else {
        (sum / count as f64) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The default options with `seeds` seeds of every procedural creature.
    fn with_procedural(seeds: u64) -> BuildOptions {
        BuildOptions {
            procedural_seeds: seeds,
            ..BuildOptions::default()
        }
    }

    #[test]
    fn procedural_creatures_join_the_training_split_as_their_own_families() {
        let dir = tempfile::tempdir().unwrap();
        let opts = with_procedural(2);
        let ds = build_dataset(dir.path(), &[], &opts).unwrap();
        assert_eq!(
            ds.rigs.len(),
            10,
            "2 seeds of 5 kinds, each with a moving clip"
        );
        let families: std::collections::BTreeSet<&str> =
            ds.rigs.iter().map(|r| r.family.as_str()).collect();
        assert_eq!(families.len(), 5);
        assert!(families.iter().all(|f| f.starts_with(PROCEDURAL_FAMILY)));
        assert!(ds.rigs.iter().all(|r| r.split == Split::Train));
        assert!(
            ds.rigs
                .iter()
                .all(|r| r.offsets.len() >= 5 && r.offsets[0].len() == r.rest.len())
        );
        assert_eq!(
            ds.report.frames,
            ds.rigs.iter().map(|r| r.offsets.len()).sum::<usize>()
        );
        // σ_P comes from real rigs only: with none, it is the documented fallback.
        assert_eq!(ds.sigma_p, 1.0);
        // Seeds differ, and the same options rebuild the same set.
        assert_ne!(ds.rigs[0].rest, ds.rigs[5].rest);
        let again = build_dataset(dir.path(), &[], &opts).unwrap();
        assert_eq!(again.rigs[3].offsets, ds.rigs[3].offsets);
    }

    #[test]
    fn procedural_kinds_pick_the_creatures_made() {
        let dir = tempfile::tempdir().unwrap();
        let opts = BuildOptions {
            procedural_kinds: vec![Creature::Theropod, Creature::Snake],
            ..with_procedural(1)
        };
        let ds = build_dataset(dir.path(), &[], &opts).unwrap();
        let families: Vec<&str> = ds.rigs.iter().map(|r| r.family.as_str()).collect();
        assert_eq!(families, ["procedural/theropod", "procedural/snake"]);
        // Seed 0's theropod has an unweighted body, so its nodes form a forest: the spine,
        // the tail and each leg hang from no node.
        let theropod = &ds.rigs[0];
        assert_eq!(theropod.parents.len(), theropod.rest.len());
        assert_eq!(theropod.parents.iter().filter(|p| p.is_none()).count(), 4);
    }

    #[test]
    fn the_repertoire_adds_whole_body_clips_to_the_same_creatures() {
        let dir = tempfile::tempdir().unwrap();
        let cycle_only = with_procedural(1);
        let with_repertoire = BuildOptions {
            procedural_repertoire: true,
            ..with_procedural(1)
        };
        let a = build_dataset(dir.path(), &[], &cycle_only).unwrap();
        let b = build_dataset(dir.path(), &[], &with_repertoire).unwrap();
        assert_eq!(a.rigs.len(), b.rigs.len());
        for (x, y) in a.rigs.iter().zip(&b.rigs) {
            assert_eq!((&x.rest, &x.parents), (&y.rest, &y.parents), "{}", x.path);
            // The cycle comes first and is unchanged; the other clips follow it in order.
            assert_eq!(y.clips[0], x.clips[0]);
            assert_eq!(y.offsets[..x.offsets.len()], x.offsets[..]);
            let names: Vec<&str> = y.clips.iter().map(|c| c.name.as_str()).collect();
            assert!(names.ends_with(&["jump", "attack", "death"]), "{names:?}");
            let spans_cover = y.clips.iter().map(|c| c.len).sum::<usize>();
            assert_eq!(spans_cover, y.offsets.len());
            assert!(
                y.clips
                    .windows(2)
                    .all(|w| w[1].start == w[0].start + w[0].len)
            );
        }
    }
}
