//! Bone-length guidance and the DDIM plan shift of plain sampling, through the shipped
//! default weights: the guidance must cut the raw bone-length error, both must stay
//! reproducible and reach the sampler, and bad values are refused by name.

use std::sync::Arc;

use models::eval::bone_length_error;
use models::pose_space::{
    DEFAULT_BONE_GUIDANCE, JobOutput, JobRequest, MAX_BONE_GUIDANCE, ModelError, PoseSpace,
    PreparedPoseRig, SamplerSpec,
};
use models::rig::procedural::{self, Creature};

fn request(bone_guidance: f32) -> JobRequest {
    shifted_request(bone_guidance, 1.0)
}

fn shifted_request(bone_guidance: f32, plan_shift: f32) -> JobRequest {
    JobRequest::Sample {
        count: 24,
        seed: 5,
        sampler: SamplerSpec::Ddim {
            steps: 25,
            eta: 0.0,
            plan_shift,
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
    let (space, rig) = default_space_with(Creature::Snake, 2);
    let a = space.run(&rig, request(DEFAULT_BONE_GUIDANCE)).unwrap();
    let b = space.run(&rig, request(DEFAULT_BONE_GUIDANCE)).unwrap();
    let c = space.run(&rig, request(0.0)).unwrap();
    assert_eq!(a, b, "same seed, same guidance, same poses");
    assert_ne!(a, c, "the guidance changes the poses");
}

#[test]
fn bad_bone_guidance_is_refused_by_name() {
    let (space, rig) = default_space_with(Creature::Biped, 1);
    for bad in [-0.5, f32::NAN, f32::INFINITY, MAX_BONE_GUIDANCE * 2.0] {
        assert_refused(&space, &rig, request(bad), "bone_guidance");
    }
}

/// The shipped default weights and one of the procedural creatures, prepared.
fn default_space_with(kind: Creature, seed: u64) -> (PoseSpace, Arc<PreparedPoseRig>) {
    let space = PoseSpace::load_default().expect("default weights");
    let rig = space
        .prepare(Arc::new(procedural::build(kind, seed).rig))
        .expect("prepare");
    (space, rig)
}

/// `req` must be refused as an invalid `field`.
fn assert_refused(space: &PoseSpace, rig: &Arc<PreparedPoseRig>, req: JobRequest, field: &str) {
    let what = format!("{req:?}");
    match space.new_job(rig, req) {
        Err(ModelError::InvalidArgument { field: f, reason }) => {
            assert_eq!(f, field, "{reason}");
        }
        Err(other) => panic!("{what}: {other}"),
        Ok(_) => panic!("{what} was accepted"),
    }
}

#[test]
fn the_plan_shift_reaches_the_sampler_and_bad_shifts_are_refused_by_name() {
    let (space, rig) = default_space_with(Creature::Quadruped, 4);
    let shifted = |s: f32| {
        space
            .run(&rig, shifted_request(DEFAULT_BONE_GUIDANCE, s))
            .unwrap()
    };
    let card = space.meta().ddim_plan_shift;
    assert_eq!(
        shifted(card),
        shifted(card),
        "same seed, same shift, same poses"
    );
    assert_ne!(shifted(0.4), shifted(1.0), "the shift changes the poses");
    for bad in [0.0, -1.0, f32::NAN, 11.0] {
        let req = shifted_request(DEFAULT_BONE_GUIDANCE, bad);
        assert_refused(&space, &rig, req, "plan_shift");
    }
}
