//! Bone-length guidance of plain sampling, through the shipped default weights: it must cut
//! the raw bone-length error, stay reproducible, and refuse bad strengths by name.

use std::sync::Arc;

use models::eval::bone_length_error;
use models::pose_space::{
    DEFAULT_BONE_GUIDANCE, JobOutput, JobRequest, MAX_BONE_GUIDANCE, ModelError, PoseSpace,
    PreparedPoseRig, SamplerSpec,
};
use models::rig::procedural::{self, Creature};

fn request(bone_guidance: f32) -> JobRequest {
    JobRequest::Sample {
        count: 24,
        seed: 5,
        sampler: SamplerSpec::Ddim {
            steps: 25,
            eta: 0.0,
        },
        bone_guidance,
    }
}

/// Mean relative bone-length error of the sampled poses (model nodes, normalised frame).
fn bone_error(space: &PoseSpace, rig: &Arc<PreparedPoseRig>, bone_guidance: f32) -> f64 {
    let JobOutput::Poses { poses } = space.run(rig, request(bone_guidance)).expect("sample") else {
        panic!("a sample returns poses");
    };
    let nodes: Vec<Vec<[f32; 3]>> = poses.iter().map(|p| rig.nodes_normalised(p)).collect();
    let rest: Vec<[f32; 3]> = rig.rest_normalised().iter().map(|p| p.to_array()).collect();
    bone_length_error(&nodes, &rest, &rig.rig.node_parents).expect("bone error")
}

#[test]
fn bone_guidance_cuts_the_raw_bone_error() {
    let space = PoseSpace::load_default().expect("default weights");
    for kind in [Creature::Quadruped, Creature::Bird] {
        let rig = space
            .prepare(Arc::new(procedural::build(kind, 3).rig))
            .expect("prepare");
        let plain = bone_error(&space, &rig, 0.0);
        let guided = bone_error(&space, &rig, DEFAULT_BONE_GUIDANCE);
        eprintln!("{kind:?}: bone error plain {plain:.4}, guided {guided:.4}");
        assert!(
            guided < 0.75 * plain,
            "{kind:?}: guided {guided} vs plain {plain}"
        );
    }
}

#[test]
fn guided_samples_are_reproducible() {
    let space = PoseSpace::load_default().expect("default weights");
    let rig = space
        .prepare(Arc::new(procedural::build(Creature::Snake, 2).rig))
        .expect("prepare");
    let a = space.run(&rig, request(DEFAULT_BONE_GUIDANCE)).unwrap();
    let b = space.run(&rig, request(DEFAULT_BONE_GUIDANCE)).unwrap();
    let c = space.run(&rig, request(0.0)).unwrap();
    assert_eq!(a, b, "same seed, same guidance, same poses");
    assert_ne!(a, c, "the guidance changes the poses");
}

#[test]
fn bad_bone_guidance_is_refused_by_name() {
    let space = PoseSpace::load_default().expect("default weights");
    let rig = space
        .prepare(Arc::new(procedural::build(Creature::Biped, 1).rig))
        .expect("prepare");
    for bad in [-0.5, f32::NAN, f32::INFINITY, MAX_BONE_GUIDANCE * 2.0] {
        match space.new_job(&rig, request(bad)) {
            Err(ModelError::InvalidArgument { field, reason }) => {
                assert_eq!(field, "bone_guidance", "{reason}");
            }
            Err(other) => panic!("{bad}: {other}"),
            Ok(_) => panic!("{bad} was accepted"),
        }
    }
}
