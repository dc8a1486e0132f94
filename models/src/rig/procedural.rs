//! Procedural test creatures: skeleton, capsule mesh, smooth skin weights and a looping clip,
//! all made by project code so tests never need outside assets (DESIGN.md §8).
//!
//! Every creature faces +Z with +Y up, in metres. Proportions vary with the seed; the same
//! (creature, seed) always gives the same rig, bit for bit. Each one exercises a part of the
//! node-set logic:
//! - quadruped: an unweighted IK control bone under the root, and non-joint "socket" nodes
//!   between the chest and the front legs (a non-identity [`Joint::pre`]);
//! - biped: an unweighted `Root` bone on the floor above the hips (so the hips are a root
//!   *node* under a non-node joint), an unweighted knee pole, and an armature node with a −90° X
//!   rotation and 0.01 scale above the skeleton (like many exporters write);
//! - snake: a chain with an unweighted helper joint between two weighted ones;
//! - centipede: 5·segments + 5 joints (50 for 9 segments, the benchmark size);
//! - bird: wings and a flapping clip;
//! - theropod: a tailed biped with a level body (a T. rex or a hadrosaur), short arms and a
//!   long tail;
//! - sauropod: a tailed quadruped with a long neck and a long tail (an Apatosaurus to a
//!   Stegosaurus).
//!
//! The two tailed kinds draw, half the time, an unweighted body root, so that their weighted
//! joints form a forest of separate trees (legs, neck, tail), as several exported dinosaur rigs
//! have; and their attack turns the whole body about the vertical, as such rigs' attacks do.
//!
//! Keyframes are local TRS per joint ([`ProceduralRig::keyframes`]); the rig's [`Clip`] holds
//! their FK world positions.
//!
//! [`repertoire`] gives a creature more clips than its cycle, for training data: idle, run,
//! jump (the root lifts, joints fold), attack (the front rears up) and death (the body rolls
//! onto its side, or for a biped sometimes its back or face, then holds), with sizes, bend
//! directions and the side of the fall drawn from the seed.

use std::f32::consts::{FRAC_PI_2, TAU};

use glam::{Mat4, Quat, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::export::{ExportError, ExportOptions, export_glb};
use super::kinematics::fk_unchecked;
use super::types::{Clip, Influences, Joint, Mesh, Rig, Trs, swing};

/// Keyframes in every procedural clip (one loop of the cycle).
pub const KEYFRAMES: usize = 30;
/// Keyframe rate of every procedural clip.
pub const FPS: f32 = 30.0;
/// Radial segments of each capsule.
const SEGMENTS: usize = 8;
/// Fewest and most body segments [`centipede`] accepts (40 to 60 joints).
pub const CENTIPEDE_SEGMENTS: std::ops::RangeInclusive<usize> = 7..=11;

/// The kinds of procedural creature.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Creature {
    /// Four legs, spine, neck, head and tail; 27 joints (26 weighted).
    Quadruped,
    /// Two legs, two arms, spine and head; 24 joints (22 weighted).
    Biped,
    /// A chain of 14–19 joints with one unweighted helper inside.
    Snake,
    /// A many-legged crawler with 45–55 joints (see [`centipede`] for an exact count).
    Centipede,
    /// Two wings, two legs, neck and tail; 23 joints.
    Bird,
    /// Two legs, two short arms, a level spine, neck, head and a 4–6 bone tail; 26–28 joints.
    Theropod,
    /// Four legs, a 2–4 bone neck and a 4–6 bone tail; 27–31 joints.
    Sauropod,
}

impl Creature {
    /// Every creature, in a fixed order.
    pub const ALL: [Creature; 7] = [
        Creature::Quadruped,
        Creature::Biped,
        Creature::Snake,
        Creature::Centipede,
        Creature::Bird,
        Creature::Theropod,
        Creature::Sauropod,
    ];

    /// The creatures that training data was made of until session 12, and still is by
    /// default ([`crate::data::BuildOptions::procedural_kinds`]), so that older recipes
    /// rebuild the same dataset.
    pub const CLASSIC: [Creature; 5] = [
        Creature::Quadruped,
        Creature::Biped,
        Creature::Snake,
        Creature::Centipede,
        Creature::Bird,
    ];

    /// Lower-case name, used for file names.
    pub fn name(self) -> &'static str {
        match self {
            Creature::Quadruped => "quadruped",
            Creature::Biped => "biped",
            Creature::Snake => "snake",
            Creature::Centipede => "centipede",
            Creature::Bird => "bird",
            Creature::Theropod => "theropod",
            Creature::Sauropod => "sauropod",
        }
    }

    /// Whether the creature's attack turns its whole body about the vertical.
    fn turns_to_strike(self) -> bool {
        matches!(self, Creature::Theropod | Creature::Sauropod)
    }

    /// Name of the creature's animation clip.
    pub fn clip_name(self) -> &'static str {
        match self {
            Creature::Quadruped | Creature::Biped | Creature::Theropod | Creature::Sauropod => {
                "walk"
            }
            Creature::Snake => "slither",
            Creature::Centipede => "crawl",
            Creature::Bird => "flap",
        }
    }

    /// Parses a [`Creature::name`].
    pub fn from_name(name: &str) -> Option<Creature> {
        Creature::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// A procedural rig and its animation as local transforms.
#[derive(Clone, Debug, PartialEq)]
pub struct ProceduralRig {
    /// The rig, with mesh, skin weights and one clip (FK world positions of `keyframes`).
    pub rig: Rig,
    /// Per keyframe, the glTF-local TRS of every joint ([`Rig::joints`] order).
    pub keyframes: Vec<Vec<Trs>>,
}

impl ProceduralRig {
    /// The GLB of this rig with its clip ([`export_glb`] with its keyframes).
    pub fn glb(&self) -> Result<Vec<u8>, ExportError> {
        let clip_name = self
            .rig
            .clips
            .first()
            .map_or_else(|| "clip".to_string(), |c| c.name.clone());
        export_glb(
            &self.rig,
            &self.keyframes,
            &ExportOptions {
                fps: FPS,
                clip_name,
            },
        )
    }
}

/// Builds a creature. Deterministic in `(kind, seed)`.
pub fn build(kind: Creature, seed: u64) -> ProceduralRig {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ salt(kind));
    creature(kind, &mut rng).finish(kind.name(), kind.clip_name())
}

/// The creature of [`build`] once per clip of its repertoire: first its cycle (the clip
/// [`build`] gives, bit for bit), then idle, run, jump, attack and death, where the whole
/// body lifts, rears up or falls over (DESIGN.md §8: training data made by project code).
/// Every entry holds the same rig with one clip. Deterministic in `(kind, seed)`.
pub fn repertoire(kind: Creature, seed: u64) -> Vec<ProceduralRig> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ salt(kind));
    creature(kind, &mut rng).finish_repertoire(kind)
}

/// The unfinished creature of `kind`: skeleton and oscillators.
fn creature(kind: Creature, rng: &mut ChaCha8Rng) -> Builder<'_> {
    match kind {
        Creature::Quadruped => quadruped(rng),
        Creature::Biped => biped(rng),
        Creature::Snake => snake(rng),
        Creature::Centipede => {
            let n = rng.random_range(8..=10);
            centipede_with(rng, n)
        }
        Creature::Bird => bird(rng),
        Creature::Theropod => theropod(rng),
        Creature::Sauropod => sauropod(rng),
    }
}

/// A centipede with exactly `segments` body segments (5·segments + 5 joints, all weighted),
/// clamped to [`CENTIPEDE_SEGMENTS`]. `centipede(9, seed)` is the 50-joint benchmark rig.
pub fn centipede(segments: usize, seed: u64) -> ProceduralRig {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ salt(Creature::Centipede));
    let n = segments.clamp(*CENTIPEDE_SEGMENTS.start(), *CENTIPEDE_SEGMENTS.end());
    // Draw the segment count the way `build` does, so both share proportions for a seed.
    let _ = rng.random_range(8..=10);
    let kind = Creature::Centipede;
    centipede_with(&mut rng, n).finish(kind.name(), kind.clip_name())
}

/// The GLB of a creature with its clip. Deterministic in `(kind, seed)`.
pub fn glb(kind: Creature, seed: u64) -> Result<Vec<u8>, ExportError> {
    build(kind, seed).glb()
}

/// The same creature with joint `name` cut loose from its parent into a second skeleton root
/// (its world pose unchanged at rest and in every keyframe), for multi-root tests. `None` when
/// no joint has that name or it is already a root.
pub fn with_detached_root(built: &ProceduralRig, name: &str) -> Option<ProceduralRig> {
    let j = built.rig.joints.iter().position(|x| x.name == name)?;
    built.rig.joints[j].parent?;
    let mut out = built.clone();
    let keyed_world: Vec<Mat4> = built
        .keyframes
        .iter()
        .map(|locals| fk_unchecked(&built.rig, locals)[j])
        .collect();
    let joint = &mut out.rig.joints[j];
    joint.parent = None;
    joint.pre = Mat4::IDENTITY;
    joint.rest_local = Trs::from_matrix(&joint.rest_world);
    for (locals, world) in out.keyframes.iter_mut().zip(&keyed_world) {
        locals[j] = Trs::from_matrix(world);
    }
    out.rig.rebuild_node_set();
    Some(out)
}

fn salt(kind: Creature) -> u64 {
    match kind {
        Creature::Quadruped => 0x9e37_79b9_7f4a_7c15,
        Creature::Biped => 0xbf58_476d_1ce4_e5b9,
        Creature::Snake => 0x94d0_49bb_1331_11eb,
        Creature::Centipede => 0x2545_f491_4f6c_dd1d,
        Creature::Bird => 0xd6e8_feb8_6659_fd93,
        Creature::Theropod => 0x6a09_e667_f3bc_c909,
        Creature::Sauropod => 0xbb67_ae85_84ca_a73b,
    }
}

// ---------------------------------------------------------------------------------------------
// The builder.

/// What a joint does in the skin.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    /// Carries skin weight: a model node.
    Deform,
    /// Unweighted joint inside a chain: the geometry around it follows its weighted ancestor.
    Helper,
    /// Unweighted control bone (IK target, pole, root on the floor): no geometry.
    Control,
}

struct Spec {
    name: String,
    parent: Option<usize>,
    pos: Vec3,
    kind: Kind,
    radius: f32,
    pre: Mat4,
    twist: f32,
}

/// One oscillator on a joint: `offset + amp · sin(2π (freq · τ + phase))` radians about a
/// rest-world axis, with τ ∈ [0, 1) over the clip.
#[derive(Clone, Copy)]
struct Osc {
    axis: Vec3,
    amp: f32,
    phase: f32,
    freq: f32,
    offset: f32,
}

struct Builder<'r> {
    rng: &'r mut ChaCha8Rng,
    specs: Vec<Spec>,
    osc: Vec<Vec<Osc>>,
    /// World displacement of the root over the whole clip (forward travel).
    travel: Vec3,
    /// Vertical bob amplitude of the root and its frequency per clip.
    bob: (f32, f32),
}

impl<'r> Builder<'r> {
    fn new(rng: &'r mut ChaCha8Rng) -> Self {
        Builder {
            rng,
            specs: Vec::new(),
            osc: Vec::new(),
            travel: Vec3::ZERO,
            bob: (0.0, 2.0),
        }
    }

    fn vary(&mut self, lo: f32, hi: f32) -> f32 {
        self.rng.random_range(lo..hi)
    }

    fn add(&mut self, name: &str, parent: Option<usize>, pos: Vec3, kind: Kind, r: f32) -> usize {
        // A random twist about the bone gives every joint a non-trivial rest rotation, as
        // exported rigs have.
        let twist = self.vary(-0.6, 0.6);
        self.specs.push(Spec {
            name: name.to_string(),
            parent,
            pos,
            kind,
            radius: r,
            pre: Mat4::IDENTITY,
            twist,
        });
        self.osc.push(Vec::new());
        self.specs.len() - 1
    }

    fn bone(&mut self, name: &str, parent: usize, pos: Vec3, r: f32) -> usize {
        self.add(name, Some(parent), pos, Kind::Deform, r)
    }

    fn pos(&self, j: usize) -> Vec3 {
        self.specs[j].pos
    }

    fn osc(&mut self, j: usize, axis: Vec3, amp: f32, phase: f32, freq: f32, offset: f32) {
        self.osc[j].push(Osc {
            axis,
            amp,
            phase,
            freq,
            offset,
        });
    }

    /// The creature with its cycle clip.
    fn finish(self, name: &str, clip_name: &str) -> ProceduralRig {
        let (rig, rest_rot) = self.rig(name);
        let keyframes = self.keyframes(&rig, &rest_rot, &Style::CYCLE, &[]);
        with_clip(rig, clip_name, keyframes)
    }

    /// The creature once per clip of [`repertoire`]: the cycle, then the whole-body clips,
    /// their sizes and directions drawn from the builder's generator.
    fn finish_repertoire(mut self, kind: Creature) -> Vec<ProceduralRig> {
        let (rig, rest_rot) = self.rig(kind.name());
        let mut out = Vec::with_capacity(1 + REPERTOIRE.len());
        let cycle = self.keyframes(&rig, &rest_rot, &Style::CYCLE, &[]);
        out.push(with_clip(rig.clone(), kind.clip_name(), cycle));
        for (clip_name, base) in REPERTOIRE {
            let style = self.draw_style(&base, kind);
            // Each joint bends its own way in a whole-body clip: a sign and size per joint.
            let bends: Vec<f32> = (0..self.specs.len())
                .map(|_| self.vary(-1.0, 1.0))
                .collect();
            let keyframes = self.keyframes(&rig, &rest_rot, &style, &bends);
            out.push(with_clip(rig.clone(), clip_name, keyframes));
        }
        out
    }

    /// One clip's variant of a repertoire style: sizes jittered, falls to a random side (and,
    /// for a biped, half the time backwards or forwards instead).
    fn draw_style(&mut self, base: &Style, kind: Creature) -> Style {
        let mut st = *base;
        st.amp *= self.vary(0.8, 1.25);
        st.flex *= self.vary(0.7, 1.3);
        st.lift *= self.vary(0.7, 1.3);
        st.pitch *= self.vary(0.7, 1.3);
        if self.rng.random_bool(0.5) {
            st.roll = -st.roll;
        }
        if kind.turns_to_strike() && st.yaw != 0.0 {
            // Only these kinds draw here, so the other kinds' clips stay as they were.
            st.yaw *= self.vary(0.6, 1.4) * if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        } else {
            st.yaw = 0.0;
        }
        if kind == Creature::Snake {
            // Already on the floor: a snake's fall is its body going limp, not a roll.
            st.roll = 0.0;
        } else if base.hold && kind == Creature::Biped && self.rng.random_bool(0.5) {
            // Fall on the back or the face rather than the side.
            st.pitch = st.roll.abs() * if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
            st.roll = 0.0;
        }
        st
    }

    /// The rig at rest (no clip) and every joint's rest-world rotation.
    fn rig(&self, name: &str) -> (Rig, Vec<Quat>) {
        let n = self.specs.len();
        let mut joints: Vec<Joint> = Vec::with_capacity(n);
        let mut rest_rot: Vec<Quat> = Vec::with_capacity(n);
        for (j, s) in self.specs.iter().enumerate() {
            let primary = self
                .specs
                .iter()
                .skip(j + 1)
                .find(|c| c.parent == Some(j) && c.kind != Kind::Control);
            let inherited = s.parent.map_or(Quat::IDENTITY, |p| rest_rot[p]);
            let aim = primary
                .map(|c| c.pos - s.pos)
                .filter(|d| d.length() > 1e-6)
                .map_or(inherited, |d| swing(Vec3::Y, d));
            let rot = (aim * Quat::from_rotation_y(s.twist)).normalize();
            rest_rot.push(rot);
            let frame = match s.parent {
                Some(p) => joints[p].rest_world * s.pre,
                None => s.pre,
            };
            // Joints carry the scale of the frame they hang in, so every local scale is 1.
            let scale = frame.x_axis.truncate().length();
            let rest_world = Mat4::from_scale_rotation_translation(Vec3::splat(scale), rot, s.pos);
            let rest_local = Trs::from_matrix(&(frame.inverse() * rest_world));
            joints.push(Joint {
                node: j,
                name: s.name.clone(),
                parent: s.parent,
                pre: s.pre,
                rest_local,
                rest_world,
                is_node: s.kind == Kind::Deform,
            });
        }
        let mesh = capsule_mesh(&self.specs);
        let mut rig = Rig {
            name: name.to_string(),
            joints,
            nodes: Vec::new(),
            node_parents: Vec::new(),
            mesh: Some(mesh),
            clips: Vec::new(),
            warnings: Vec::new(),
            source_glb: None,
        };
        rig.rebuild_node_set();

        (rig, rest_rot)
    }

    /// One clip's keyframes in `style`. `bends` holds a factor in [-1, 1] per joint for the
    /// style's flex (empty: none).
    fn keyframes(
        &self,
        rig: &Rig,
        rest_rot: &[Quat],
        style: &Style,
        bends: &[f32],
    ) -> Vec<Vec<Trs>> {
        // Whole-body moves pivot on the floor below the root and lift by the creature's height.
        let height = self.specs.iter().map(|s| s.pos.y).fold(0.0f32, f32::max);
        let mut keyframes = Vec::with_capacity(KEYFRAMES);
        for k in 0..KEYFRAMES {
            let tau = k as f32 / KEYFRAMES as f32;
            let env = if style.hold {
                smoothstep(0.05, 0.6, tau)
            } else {
                (std::f32::consts::PI * tau).sin().powi(2)
            };
            let mut locals: Vec<Trs> = rig.joints.iter().map(|j| j.rest_local).collect();
            for (j, local) in locals.iter_mut().enumerate() {
                let mut delta = Quat::IDENTITY;
                for o in &self.osc[j] {
                    let angle =
                        o.offset + style.amp * o.amp * (TAU * (o.freq * tau + o.phase)).sin();
                    // A rest-world axis seen from the joint's own rest frame.
                    let axis = (rest_rot[j].inverse() * o.axis).normalize();
                    delta *= Quat::from_axis_angle(axis, angle);
                }
                if let (Some(bend), Some(o)) = (bends.get(j), self.osc[j].first()) {
                    let axis = (rest_rot[j].inverse() * o.axis).normalize();
                    let reach = self.osc[j].iter().map(|o| o.amp.abs()).fold(0.0, f32::max);
                    delta *= Quat::from_axis_angle(axis, bend * style.flex * reach * env);
                }
                local.rotation = (local.rotation * delta).normalize();
                if rig.joints[j].parent.is_none() {
                    let offset = style.travel
                        * (self.travel * tau
                            + Vec3::Y * self.bob.0 * (TAU * self.bob.1 * tau).sin());
                    let target = self.specs[j].pos + offset;
                    let pre = rig.joints[j].pre;
                    local.translation = pre.inverse().transform_point3(target);
                    if style.roll != 0.0
                        || style.pitch != 0.0
                        || style.lift != 0.0
                        || style.yaw != 0.0
                    {
                        let root = self.specs[j].pos;
                        let pivot = Vec3::new(root.x, 0.0, root.z);
                        let mut turn = Quat::from_rotation_z(style.roll * env)
                            * Quat::from_rotation_x(style.pitch * env);
                        if style.yaw != 0.0 {
                            // Kept out of the product when zero, so older clips stay bit-equal.
                            turn = Quat::from_rotation_y(style.yaw * env) * turn;
                        }
                        let body =
                            Mat4::from_translation(pivot + Vec3::Y * style.lift * height * env)
                                * Mat4::from_quat(turn)
                                * Mat4::from_translation(-pivot);
                        // The root hangs in `pre`: move its world matrix, then re-express it.
                        *local = Trs::from_matrix(&(pre.inverse() * body * pre * local.matrix()));
                    }
                }
            }
            keyframes.push(locals);
        }
        keyframes
    }
}

/// A style of clip: how it plays the creature's oscillators and what its whole body does.
#[derive(Clone, Copy, Debug)]
struct Style {
    /// Scale of every oscillator's amplitude.
    amp: f32,
    /// Scale of the forward travel and the vertical bob.
    travel: f32,
    /// Extra bend of every oscillating joint, in units of its largest amplitude, at full
    /// envelope (times the joint's factor in `bends`).
    flex: f32,
    /// Root lift at full envelope, as a share of the creature's height.
    lift: f32,
    /// Whole-body roll about +Z (the facing axis) at full envelope, radians.
    roll: f32,
    /// Whole-body pitch about +X at full envelope, radians (negative rears the front up).
    pitch: f32,
    /// Whole-body turn about +Y at full envelope, radians; only the kinds that
    /// [`Creature::turns_to_strike`] keep it, with a drawn size and side.
    yaw: f32,
    /// The envelope eases in and holds (a fall) rather than rising and falling back.
    hold: bool,
}

impl Style {
    /// The looping cycle every creature has (walk, slither, crawl, flap).
    const CYCLE: Style = Style {
        amp: 1.0,
        travel: 1.0,
        flex: 0.0,
        lift: 0.0,
        roll: 0.0,
        pitch: 0.0,
        yaw: 0.0,
        hold: false,
    };
}

/// The whole-body clips of [`repertoire`] after the cycle, by name.
const REPERTOIRE: [(&str, Style); 5] = [
    (
        "idle",
        Style {
            amp: 0.25,
            travel: 0.0,
            ..Style::CYCLE
        },
    ),
    (
        "run",
        Style {
            amp: 1.7,
            travel: 2.0,
            ..Style::CYCLE
        },
    ),
    (
        "jump",
        Style {
            amp: 0.3,
            travel: 0.5,
            flex: 1.2,
            lift: 0.5,
            pitch: -0.2,
            ..Style::CYCLE
        },
    ),
    (
        "attack",
        Style {
            amp: 0.5,
            travel: 0.0,
            flex: 0.8,
            pitch: -0.45,
            yaw: 1.4,
            ..Style::CYCLE
        },
    ),
    (
        "death",
        Style {
            amp: 0.1,
            travel: 0.0,
            flex: 1.0,
            lift: 0.05,
            roll: FRAC_PI_2,
            hold: true,
            ..Style::CYCLE
        },
    ),
];

/// `rig` with one clip: the FK world positions of `keyframes`.
fn with_clip(mut rig: Rig, clip_name: &str, keyframes: Vec<Vec<Trs>>) -> ProceduralRig {
    let frames = keyframes
        .iter()
        .map(|locals| {
            let world = fk_unchecked(&rig, locals);
            world.iter().map(|m| m.w_axis.truncate()).collect()
        })
        .collect();
    rig.clips.push(Clip {
        name: clip_name.to_string(),
        fps: FPS,
        frames,
    });
    ProceduralRig { rig, keyframes }
}

// ---------------------------------------------------------------------------------------------
// The mesh: a capsule around every bone, weights falling off smoothly into adjacent bones.

fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// The nearest Deform joint at or above `j`.
fn deform_at_or_above(specs: &[Spec], mut j: Option<usize>) -> Option<usize> {
    while let Some(i) = j {
        if specs[i].kind == Kind::Deform {
            return Some(i);
        }
        j = specs[i].parent;
    }
    None
}

fn capsule_mesh(specs: &[Spec]) -> Mesh {
    let mut mesh = Mesh::default();
    let mut rows: Vec<Vec<(u16, f32)>> = Vec::new();
    for (j, s) in specs.iter().enumerate() {
        let Some(p) = s.parent else { continue };
        if s.kind == Kind::Control || specs[p].kind == Kind::Control {
            continue;
        }
        let Some(owner) = deform_at_or_above(specs, Some(p)) else {
            continue;
        };
        let end = (s.kind == Kind::Deform).then_some(j);
        let start = deform_at_or_above(specs, specs[owner].parent);
        add_capsule(
            &mut mesh,
            &mut rows,
            [specs[p].pos, s.pos],
            [specs[p].radius, s.radius],
            [start, Some(owner), end],
        );
    }
    let mut inf = Influences {
        offsets: vec![0],
        ..Influences::default()
    };
    for row in rows {
        for (j, w) in row {
            inf.joints.push(j);
            inf.weights.push(w);
        }
        inf.offsets.push(inf.joints.len() as u32);
    }
    mesh.influences = inf;
    mesh
}

/// Skin weights at parameter `t` along a bone owned by `owner`: up to half blends into the
/// weighted joint above near `t = 0` and into the bone's end joint near `t = 1`, so weights are
/// continuous where neighbouring capsules meet.
fn weights_at(t: f32, [start, owner, end]: [Option<usize>; 3]) -> Vec<(u16, f32)> {
    let a = end.map_or(0.0, |_| 0.5 * smoothstep(0.5, 1.0, t));
    let b = start.map_or(0.0, |_| 0.5 * (1.0 - smoothstep(0.0, 0.5, t)));
    let mut row = Vec::with_capacity(3);
    if let Some(o) = owner {
        row.push((o as u16, 1.0 - a - b));
    }
    if let (Some(e), true) = (end, a > 0.0) {
        row.push((e as u16, a));
    }
    if let (Some(s), true) = (start, b > 0.0) {
        row.push((s as u16, b));
    }
    row
}

fn add_capsule(
    mesh: &mut Mesh,
    rows: &mut Vec<Vec<(u16, f32)>>,
    [a, b]: [Vec3; 2],
    [ra, rb]: [f32; 2],
    joints: [Option<usize>; 3],
) {
    let axis = b - a;
    let len = axis.length();
    if len < 1e-6 {
        return;
    }
    let d = axis / len;
    let (u, v) = d.any_orthonormal_pair();
    let c45 = std::f32::consts::FRAC_1_SQRT_2;
    // (axial offset from a, ring radius, weight parameter t); poles have radius 0.
    let mut profile: Vec<(f32, f32, f32)> = vec![(-ra, 0.0, 0.0), (-ra * c45, ra * c45, 0.0)];
    for k in 0..4 {
        let t = k as f32 / 3.0;
        profile.push((len * t, ra + (rb - ra) * t, t));
    }
    profile.push((len + rb * c45, rb * c45, 1.0));
    profile.push((len + rb, 0.0, 1.0));

    let base = mesh.positions.len() as u32;
    let mut ring_start = Vec::with_capacity(profile.len());
    for &(s, rho, t) in &profile {
        ring_start.push(mesh.positions.len() as u32);
        let count = if rho == 0.0 { 1 } else { SEGMENTS };
        for i in 0..count {
            let ang = TAU * i as f32 / SEGMENTS as f32;
            let p = a + d * s + (u * ang.cos() + v * ang.sin()) * rho;
            // Capsule normals point away from the nearest point of the core segment.
            let core = a + d * s.clamp(0.0, len);
            let nrm = (p - core).try_normalize().unwrap_or(d * s.signum());
            mesh.positions.push(p);
            mesh.normals.push(nrm);
            rows.push(weights_at(t, joints));
        }
    }
    let last = profile.len() - 1;
    let ring = |k: usize, i: usize| ring_start[k] + (i % SEGMENTS) as u32;
    for i in 0..SEGMENTS {
        // Winding is counter-clockwise seen from outside (u × v = d).
        mesh.triangles.push([base, ring(1, i + 1), ring(1, i)]);
        for k in 1..last - 1 {
            let (p0, p1) = (ring(k, i), ring(k, i + 1));
            let (q0, q1) = (ring(k + 1, i), ring(k + 1, i + 1));
            mesh.triangles.push([p0, p1, q1]);
            mesh.triangles.push([p0, q1, q0]);
        }
        mesh.triangles
            .push([ring_start[last], ring(last - 1, i), ring(last - 1, i + 1)]);
    }
}

// ---------------------------------------------------------------------------------------------
// The creatures. Phases are in cycles; amplitudes in radians.

const X: Vec3 = Vec3::X;
const Y: Vec3 = Vec3::Y;
const Z: Vec3 = Vec3::Z;

fn v(x: f32, y: f32, z: f32) -> Vec3 {
    Vec3::new(x, y, z)
}

/// A four-legged walk: (front, side (+1 left), phase in cycles); diagonal legs step together.
const FOUR_LEGS: [(bool, f32, f32); 4] = [
    (true, 1.0, 0.0),
    (true, -1.0, 0.5),
    (false, 1.0, 0.5),
    (false, -1.0, 0.0),
];

/// Where a leg of [`FOUR_LEGS`] hangs (the chest or the hips) and its name parts (tag, side).
fn leg_slot(
    front: bool,
    side: f32,
    chest: usize,
    hips: usize,
) -> (usize, (&'static str, &'static str)) {
    let lr = if side > 0.0 { "L" } else { "R" };
    if front {
        (chest, ("front", lr))
    } else {
        (hips, ("back", lr))
    }
}

/// Adds a limb below `parent`: one bone per `(part, position, radius)`, named
/// `{tag}_{part}_{side}`, each the child of the one before. Returns the joints, base first.
fn limb<const N: usize>(
    b: &mut Builder<'_>,
    parent: usize,
    (tag, lr): (&str, &str),
    parts: [(&str, Vec3, f32); N],
) -> [usize; N] {
    let mut prev = parent;
    parts.map(|(part, pos, r)| {
        prev = b.bone(&format!("{tag}_{part}_{lr}"), prev, pos, r);
        prev
    })
}

/// A walking leg's swing about +X: hip, knee and ankle by `amp`, each a quarter cycle after
/// the one above, the knee held bent by `bend`.
fn step_leg(
    b: &mut Builder<'_>,
    [hip, knee, ankle]: [usize; 3],
    amp: [f32; 3],
    bend: f32,
    phase: f32,
) {
    b.osc(hip, X, amp[0], phase, 1.0, 0.0);
    b.osc(knee, X, amp[1], phase + 0.25, 1.0, bend);
    b.osc(ankle, X, amp[2], phase + 0.5, 1.0, 0.0);
}

fn quadruped(rng: &mut ChaCha8Rng) -> Builder<'_> {
    let mut b = Builder::new(rng);
    let body = b.vary(0.9, 1.3);
    let leg = b.vary(0.45, 0.7);
    let neck_len = b.vary(0.25, 0.4);
    let tail_len = b.vary(0.3, 0.6);
    let width = b.vary(0.12, 0.18);
    let girth = b.vary(0.12, 0.17);
    let h = leg + 0.05;

    let hips = b.add("hips", None, v(0.0, h, -body / 2.0), Kind::Deform, girth);
    let spine1 = b.bone("spine1", hips, v(0.0, h + 0.02, -body / 6.0), girth);
    let spine2 = b.bone("spine2", spine1, v(0.0, h + 0.03, body / 6.0), girth);
    let chest = b.bone("chest", spine2, v(0.0, h + 0.02, body / 2.0), girth * 1.05);
    let neck = b.bone(
        "neck",
        chest,
        b.pos(chest) + v(0.0, 0.08, 0.08),
        girth * 0.6,
    );
    let head = b.bone(
        "head",
        neck,
        b.pos(neck) + v(0.0, 0.6, 0.8) * neck_len,
        girth * 0.7,
    );
    let _nose = b.bone("nose", head, b.pos(head) + v(0.0, -0.04, 0.25), girth * 0.4);
    let tail1 = b.bone(
        "tail1",
        hips,
        b.pos(hips) + v(0.0, 0.02, -0.1),
        girth * 0.35,
    );
    let tail2 = b.bone(
        "tail2",
        tail1,
        b.pos(tail1) + v(0.0, -0.05, -tail_len / 2.0),
        0.04,
    );
    let tail3 = b.bone(
        "tail3",
        tail2,
        b.pos(tail2) + v(0.0, -0.08, -tail_len / 2.0),
        0.025,
    );
    for (j, phase) in [(spine1, 0.0), (spine2, 0.25)] {
        b.osc(j, Y, 0.06, phase, 1.0, 0.0);
    }
    for (j, phase) in [(tail1, 0.0), (tail2, 0.15), (tail3, 0.3)] {
        b.osc(j, Y, 0.35, phase, 1.0, 0.0);
    }
    b.osc(neck, X, 0.08, 0.0, 2.0, 0.0);
    b.osc(head, X, 0.1, 0.25, 2.0, 0.0);

    let mut ik_target = Vec3::ZERO;
    for (front, side, phase) in FOUR_LEGS {
        let (parent, slot) = leg_slot(front, side, chest, hips);
        let z = b.pos(parent).z;
        let upper_pos = v(side * width, h - 0.05, z);
        let upper = b.add(
            &format!("{}_upper_{}", slot.0, slot.1),
            Some(parent),
            upper_pos,
            Kind::Deform,
            girth * 0.45,
        );
        if front {
            // A non-joint socket node between the chest and the leg, as rigs often have.
            b.specs[upper].pre = Mat4::from_rotation_translation(
                Quat::from_rotation_z(side * 0.3),
                v(side * 0.05, -0.02, 0.0),
            );
        }
        let knee_z = if front { z + 0.03 } else { z - 0.05 };
        let [lower, foot, _toe] = limb(
            &mut b,
            upper,
            slot,
            [
                ("lower", v(side * width, h * 0.5, knee_z), 0.045),
                ("foot", v(side * width, 0.08, z - 0.02), 0.04),
                ("toe", v(side * width, 0.02, z + 0.1), 0.03),
            ],
        );
        step_leg(&mut b, [upper, lower, foot], [0.4, 0.3, 0.25], 0.1, phase);
        if front && side > 0.0 {
            ik_target = b.pos(foot);
        }
    }
    b.add("IK_paw_L", Some(hips), ik_target, Kind::Control, 0.0);
    b.travel = v(0.0, 0.0, 1.6 * body);
    b.bob = (0.02, 2.0);
    b
}

fn biped(rng: &mut ChaCha8Rng) -> Builder<'_> {
    let mut b = Builder::new(rng);
    let hh = b.vary(1.5, 1.9);
    let arm = b.vary(0.9, 1.1);
    let hip_w = b.vary(0.05, 0.07);
    let root = b.add("Root", None, Vec3::ZERO, Kind::Control, 0.0);
    // The armature node: Z-up, centimetres, as many exporters write it.
    b.specs[root].pre = Mat4::from_scale_rotation_translation(
        Vec3::splat(0.01),
        Quat::from_rotation_x(-FRAC_PI_2),
        Vec3::ZERO,
    );
    let hips = b.bone("hips", root, v(0.0, 0.53 * hh, 0.0), 0.085 * hh);
    let spine = b.bone("spine", hips, v(0.0, 0.62 * hh, 0.0), 0.08 * hh);
    let chest = b.bone("chest", spine, v(0.0, 0.72 * hh, 0.0), 0.09 * hh);
    let neck = b.bone("neck", chest, v(0.0, 0.84 * hh, 0.01), 0.035 * hh);
    let head = b.bone("head", neck, v(0.0, 0.88 * hh, 0.01), 0.06 * hh);
    let _top = b.bone("head_end", head, v(0.0, 0.99 * hh, 0.02), 0.055 * hh);
    b.osc(spine, Y, 0.08, 0.0, 1.0, 0.0);
    b.osc(chest, Y, 0.1, 0.5, 1.0, 0.0);
    b.osc(head, X, 0.04, 0.0, 2.0, 0.0);
    for (side, phase) in [(1.0f32, 0.0f32), (-1.0, 0.5)] {
        let lr = if side > 0.0 { "L" } else { "R" };
        let sh = b.bone(
            &format!("shoulder_{lr}"),
            chest,
            v(side * 0.03 * hh, 0.81 * hh, 0.0),
            0.04 * hh,
        );
        let up = b.bone(
            &format!("upper_arm_{lr}"),
            sh,
            v(side * 0.11 * hh, 0.81 * hh, 0.0),
            0.035 * hh,
        );
        let fore = b.bone(
            &format!("forearm_{lr}"),
            up,
            v(side * 0.2 * hh * arm, (0.81 - 0.15 * arm) * hh, -0.01),
            0.03 * hh,
        );
        let _hand = b.bone(
            &format!("hand_{lr}"),
            fore,
            v(side * 0.27 * hh * arm, (0.81 - 0.28 * arm) * hh, 0.01),
            0.025 * hh,
        );
        b.osc(up, X, 0.35, phase + 0.5, 1.0, 0.0);
        b.osc(fore, X, 0.15, phase + 0.5, 1.0, -0.3);
        let thigh = b.bone(
            &format!("thigh_{lr}"),
            hips,
            v(side * hip_w * hh, 0.5 * hh, 0.0),
            0.05 * hh,
        );
        let shin = b.bone(
            &format!("shin_{lr}"),
            thigh,
            v(side * hip_w * hh, 0.28 * hh, 0.01),
            0.04 * hh,
        );
        let foot = b.bone(
            &format!("foot_{lr}"),
            shin,
            v(side * hip_w * hh, 0.045 * hh, -0.01),
            0.03 * hh,
        );
        let _toe = b.bone(
            &format!("toe_{lr}"),
            foot,
            v(side * hip_w * hh, 0.015 * hh, 0.08 * hh),
            0.025 * hh,
        );
        b.osc(thigh, X, 0.45, phase, 1.0, 0.0);
        b.osc(shin, X, 0.4, phase + 0.2, 1.0, 0.45);
        b.osc(foot, X, 0.2, phase + 0.4, 1.0, 0.0);
    }
    b.add(
        "IK_knee_pole_L",
        Some(root),
        v(hip_w * hh, 0.3 * hh, 0.3 * hh),
        Kind::Control,
        0.0,
    );
    b.travel = v(0.0, 0.0, 1.4 * hh / 1.7);
    b.bob = (0.025, 2.0);
    b
}

fn snake(rng: &mut ChaCha8Rng) -> Builder<'_> {
    let mut b = Builder::new(rng);
    let n = b.rng.random_range(9..=14usize);
    let seg = b.vary(0.12, 0.18);
    let r = b.vary(0.05, 0.08);
    let head = b.add("head", None, v(0.0, r, 0.0), Kind::Deform, r * 1.3);
    let _snout = b.bone("snout", head, v(0.0, r * 0.9, seg * 1.2), r * 0.8);
    let neck = b.bone("neck", head, v(0.0, r, -seg), r);
    let roll = b.add(
        "neck_roll",
        Some(neck),
        v(0.0, r, -1.5 * seg),
        Kind::Helper,
        r,
    );
    b.osc(head, Y, 0.15, 0.0, 1.0, 0.0);
    b.osc(neck, Y, 0.3, -1.0 / 6.0, 1.0, 0.0);
    let mut prev = roll;
    for i in 1..=n {
        let taper = 1.0 - 0.6 * i as f32 / n as f32;
        let j = b.bone(
            &format!("body{i}"),
            prev,
            v(0.0, r, -(1.0 + i as f32) * seg),
            r * taper,
        );
        b.osc(j, Y, 0.35, -(i as f32 + 1.0) / 6.0, 1.0, 0.0);
        prev = j;
    }
    let tail_z = b.pos(prev).z - 0.8 * seg;
    let _tail = b.bone("tail", prev, v(0.0, r, tail_z), r * 0.3);
    b.travel = v(0.0, 0.0, n as f32 * seg * 0.5);
    b
}

fn centipede_with(rng: &mut ChaCha8Rng, n: usize) -> Builder<'_> {
    let mut b = Builder::new(rng);
    let seg = b.vary(0.1, 0.14);
    let w = b.vary(0.05, 0.07);
    let leg = b.vary(0.12, 0.18);
    let h = leg * 0.6;
    let mut prev = b.add("body0", None, v(0.0, h, 0.0), Kind::Deform, w);
    let head = b.bone("head", prev, v(0.0, h, 0.9 * seg), 0.9 * w);
    let _jaw = b.bone("jaw", head, v(0.0, h - 0.3 * w, 1.6 * seg), 0.4 * w);
    for (side, lr) in [(1.0f32, "L"), (-1.0, "R")] {
        let ant = b.bone(
            &format!("antenna_{lr}"),
            head,
            v(side * 0.5 * seg, h + 0.6 * w, 2.4 * seg),
            0.12 * w,
        );
        b.osc(ant, X, 0.2, 0.0, 2.0, 0.0);
    }
    for i in 0..n {
        let z = -(i as f32) * seg;
        let body = if i == 0 {
            prev
        } else {
            b.bone(&format!("body{i}"), prev, v(0.0, h, z), w)
        };
        b.osc(body, Y, 0.12, -(i as f32) / 5.0, 1.0, 0.0);
        for (side, lr) in [(1.0f32, "L"), (-1.0, "R")] {
            let upper = b.bone(
                &format!("leg{i}_upper_{lr}"),
                body,
                v(side * w * 1.1, h, z),
                0.35 * w,
            );
            let _tip = b.bone(
                &format!("leg{i}_tip_{lr}"),
                upper,
                v(side * (w + leg), 0.01, z + 0.02),
                0.2 * w,
            );
            let phase = i as f32 * 0.2 + if side > 0.0 { 0.0 } else { 0.5 };
            b.osc(upper, Y, 0.35, phase, 1.0, 0.0);
            b.osc(upper, Z, 0.2 * side, phase + 0.25, 1.0, 0.0);
        }
        prev = body;
    }
    let tail_z = b.pos(prev).z - 0.8 * seg;
    let _tail = b.bone("tail", prev, v(0.0, h, tail_z), 0.5 * w);
    b.travel = v(0.0, 0.0, n as f32 * seg * 0.6);
    b
}

fn bird(rng: &mut ChaCha8Rng) -> Builder<'_> {
    let mut b = Builder::new(rng);
    let s = b.vary(0.8, 1.2);
    let span = b.vary(0.9, 1.3);
    let h = b.vary(0.35, 0.5) * s;
    let hips = b.add("hips", None, v(0.0, h, 0.0), Kind::Deform, 0.08 * s);
    let spine = b.bone("spine", hips, v(0.0, h + 0.05 * s, 0.08 * s), 0.085 * s);
    let chest = b.bone("chest", spine, v(0.0, h + 0.08 * s, 0.16 * s), 0.08 * s);
    let neck1 = b.bone("neck1", chest, v(0.0, h + 0.16 * s, 0.22 * s), 0.04 * s);
    let neck2 = b.bone("neck2", neck1, v(0.0, h + 0.26 * s, 0.25 * s), 0.035 * s);
    let head = b.bone("head", neck2, v(0.0, h + 0.33 * s, 0.27 * s), 0.045 * s);
    let _beak = b.bone("beak", head, v(0.0, h + 0.32 * s, 0.37 * s), 0.015 * s);
    b.osc(neck1, X, 0.1, 0.0, 2.0, 0.0);
    b.osc(head, X, 0.1, 0.25, 2.0, 0.0);
    for side in [1.0f32, -1.0] {
        let lr = if side > 0.0 { "L" } else { "R" };
        let wy = h + 0.1 * s;
        let sh = b.bone(
            &format!("shoulder_{lr}"),
            chest,
            v(side * 0.06 * s, wy, 0.16 * s),
            0.03 * s,
        );
        let up = b.bone(
            &format!("wing_upper_{lr}"),
            sh,
            v(side * 0.1 * s, wy, 0.15 * s),
            0.03 * s,
        );
        let fore = b.bone(
            &format!("wing_fore_{lr}"),
            up,
            v(side * 0.3 * s * span, wy, 0.12 * s),
            0.025 * s,
        );
        let _hand = b.bone(
            &format!("wing_hand_{lr}"),
            fore,
            v(side * 0.5 * s * span, wy, 0.08 * s),
            0.015 * s,
        );
        b.osc(sh, Z, 0.1 * side, 0.0, 2.0, 0.0);
        b.osc(up, Z, 0.7 * side, 0.0, 2.0, 0.0);
        b.osc(fore, Z, 0.4 * side, 0.1, 2.0, 0.0);
        let thigh = b.bone(
            &format!("thigh_{lr}"),
            hips,
            v(side * 0.05 * s, h - 0.03 * s, 0.02 * s),
            0.03 * s,
        );
        let shin = b.bone(
            &format!("shin_{lr}"),
            thigh,
            v(side * 0.06 * s, 0.5 * h, 0.04 * s),
            0.015 * s,
        );
        let _foot = b.bone(
            &format!("foot_{lr}"),
            shin,
            v(side * 0.06 * s, 0.01, 0.09 * s),
            0.012 * s,
        );
        b.osc(thigh, X, 0.1, 0.0, 2.0, 0.0);
    }
    let tail1 = b.bone("tail1", hips, v(0.0, h, -0.1 * s), 0.05 * s);
    let _tail2 = b.bone("tail2", tail1, v(0.0, h + 0.02 * s, -0.25 * s), 0.02 * s);
    b.osc(tail1, X, 0.1, 0.0, 2.0, 0.0);
    b.travel = v(0.0, 0.0, 0.5 * s);
    b.bob = (0.05 * s, 2.0);
    b
}

/// The root of a tailed creature: its pelvis, weighted or (half the time) an unweighted body
/// bone, which leaves the weighted joints below it as separate trees.
fn tailed_root(b: &mut Builder<'_>, pos: Vec3, girth: f32) -> usize {
    let kind = if b.rng.random_bool(0.5) {
        Kind::Deform
    } else {
        Kind::Helper
    };
    b.add("body", None, pos, kind, girth)
}

/// A chain of bones ([`chain`]): `n` bones along `dir` over `len` in all, bone k of n
/// dropping a further `droop · k / n` down −Y (so the chain curves down more towards its tip)
/// and tapering over `radii`; each bone sways about `sway.0` by `sway.1` radians, the phase
/// lagging down the chain.
struct ChainSpec<'a> {
    name: &'a str,
    n: usize,
    dir: Vec3,
    len: f32,
    droop: f32,
    radii: [f32; 2],
    sway: (Vec3, f32),
}

/// Adds the chain `c` below joint `from`; returns its joints, base first.
fn chain(b: &mut Builder<'_>, from: usize, c: &ChainSpec<'_>) -> Vec<usize> {
    let step = c.dir.normalize() * c.len / c.n as f32;
    let [r0, r1] = c.radii;
    let mut prev = from;
    let mut out = Vec::with_capacity(c.n);
    for i in 0..c.n {
        let t = (i + 1) as f32 / c.n as f32;
        let pos = b.pos(prev) + step - Y * c.droop * t;
        let j = b.bone(
            &format!("{}{}", c.name, i + 1),
            prev,
            pos,
            r0 + (r1 - r0) * t,
        );
        b.osc(j, c.sway.0, c.sway.1, -0.12 * i as f32, 1.0, 0.0);
        out.push(j);
        prev = j;
    }
    out
}

/// A tail of `n` bones straight back from `root` over `len`, drooping by `droop` (see
/// [`ChainSpec`]), tapering from 0.7 `girth` to 3 cm and swaying sideways by `sway` radians.
fn tail(
    b: &mut Builder<'_>,
    root: usize,
    (n, len, droop): (usize, f32, f32),
    girth: f32,
    sway: f32,
) {
    chain(
        b,
        root,
        &ChainSpec {
            name: "tail",
            n,
            dir: -Z,
            len,
            droop,
            radii: [girth * 0.7, 0.03],
            sway: (Y, sway),
        },
    );
}

fn theropod(rng: &mut ChaCha8Rng) -> Builder<'_> {
    let mut b = Builder::new(rng);
    let h = b.vary(0.8, 1.1);
    let body = b.vary(0.5, 0.8);
    let tail_len = b.vary(0.9, 1.6);
    let neck_len = b.vary(0.25, 0.55);
    let girth = b.vary(0.14, 0.2);
    let arm = b.vary(0.12, 0.35);
    let hip_w = b.vary(0.1, 0.15);
    let tail_n = b.rng.random_range(4..=6usize);
    let root = tailed_root(&mut b, v(0.0, h, 0.0), girth);
    let spine = b.bone("spine", root, v(0.0, h + 0.04, 0.5 * body), girth);
    let chest = b.bone("chest", spine, v(0.0, h + 0.08, body), girth * 1.05);
    b.osc(spine, Y, 0.05, 0.0, 1.0, 0.0);
    let neck = chain(
        &mut b,
        chest,
        &ChainSpec {
            name: "neck",
            n: 2,
            dir: v(0.0, 0.8, 0.6),
            len: neck_len,
            droop: 0.0,
            radii: [girth * 0.6, girth * 0.5],
            sway: (X, 0.08),
        },
    );
    let head = b.bone(
        "head",
        neck[1],
        b.pos(neck[1]) + v(0.0, 0.03, 0.1),
        girth * 0.7,
    );
    let _snout = b.bone(
        "snout",
        head,
        b.pos(head) + v(0.0, -0.03, 0.3),
        girth * 0.45,
    );
    let _jaw = b.bone("jaw", head, b.pos(head) + v(0.0, -0.12, 0.22), girth * 0.3);
    b.osc(head, X, 0.1, 0.25, 2.0, 0.0);
    tail(&mut b, root, (tail_n, tail_len, 0.15), girth, 0.18);
    for (side, phase) in [(1.0f32, 0.0f32), (-1.0, 0.5)] {
        let lr = if side > 0.0 { "L" } else { "R" };
        let upper = b.bone(
            &format!("arm_upper_{lr}"),
            chest,
            b.pos(chest) + v(side * 0.1, -0.08, 0.05),
            girth * 0.25,
        );
        let fore = b.bone(
            &format!("arm_fore_{lr}"),
            upper,
            b.pos(upper) + v(side * 0.03, -0.6, 0.4) * arm,
            girth * 0.2,
        );
        let _hand = b.bone(
            &format!("hand_{lr}"),
            fore,
            b.pos(fore) + v(0.0, -0.2, 0.5) * arm,
            girth * 0.15,
        );
        b.osc(upper, X, 0.12, phase, 1.0, 0.0);
        let thigh = b.bone(
            &format!("thigh_{lr}"),
            root,
            v(side * hip_w, h - 0.05, 0.02),
            girth * 0.6,
        );
        let shin = b.bone(
            &format!("shin_{lr}"),
            thigh,
            v(side * hip_w, 0.5 * h, 0.15 * h),
            girth * 0.35,
        );
        let ankle = b.bone(
            &format!("ankle_{lr}"),
            shin,
            v(side * hip_w, 0.12 * h, -0.05 * h),
            girth * 0.25,
        );
        let _toe = b.bone(
            &format!("toe_{lr}"),
            ankle,
            v(side * hip_w, 0.02, 0.12 * h),
            girth * 0.2,
        );
        b.osc(thigh, X, 0.45, phase, 1.0, 0.0);
        b.osc(shin, X, 0.35, phase + 0.2, 1.0, -0.2);
        b.osc(ankle, X, 0.3, phase + 0.4, 1.0, 0.0);
    }
    b.travel = v(0.0, 0.0, 1.5 * h);
    b.bob = (0.03, 2.0);
    b
}

fn sauropod(rng: &mut ChaCha8Rng) -> Builder<'_> {
    let mut b = Builder::new(rng);
    let body = b.vary(0.9, 1.5);
    let leg = b.vary(0.45, 0.85);
    let neck_len = b.vary(0.3, 1.4);
    let neck_rise = b.vary(0.1, 1.0);
    let tail_len = b.vary(0.8, 1.8);
    let girth = b.vary(0.16, 0.26);
    let width = b.vary(0.14, 0.24);
    // The shoulders sit lower than the hips on a Stegosaurus, level on a sauropod.
    let front_drop = b.vary(0.0, 0.2) * leg;
    let neck_n = b.rng.random_range(2..=4usize);
    let tail_n = b.rng.random_range(4..=6usize);
    let h = leg + 0.05;
    let root = tailed_root(&mut b, v(0.0, h, -body / 2.0), girth);
    let spine = b.bone("spine", root, v(0.0, h + 0.05, 0.0), girth * 1.1);
    let chest = b.bone("chest", spine, v(0.0, h - front_drop, body / 2.0), girth);
    b.osc(spine, Y, 0.04, 0.0, 1.0, 0.0);
    let neck = chain(
        &mut b,
        chest,
        &ChainSpec {
            name: "neck",
            n: neck_n,
            dir: v(0.0, neck_rise, 1.0),
            len: neck_len,
            droop: 0.0,
            radii: [girth * 0.55, girth * 0.35],
            sway: (Y, 0.08),
        },
    );
    let top = neck[neck.len() - 1];
    let head = b.bone("head", top, b.pos(top) + v(0.0, 0.0, 0.12), girth * 0.45);
    let _snout = b.bone(
        "snout",
        head,
        b.pos(head) + v(0.0, -0.03, 0.18),
        girth * 0.3,
    );
    b.osc(head, X, 0.12, 0.25, 2.0, 0.0);
    // The tail's tip droops to half the hip height, never through the floor.
    let droop = h / (tail_n + 1) as f32;
    tail(&mut b, root, (tail_n, tail_len, droop), girth, 0.2);
    for (front, side, phase) in FOUR_LEGS {
        let (parent, slot) = leg_slot(front, side, chest, root);
        let top = b.pos(parent);
        let [upper, lower, foot, _toe] = limb(
            &mut b,
            parent,
            slot,
            [
                ("upper", v(side * width, top.y - 0.05, top.z), girth * 0.45),
                (
                    "lower",
                    v(side * width, 0.5 * top.y, top.z + 0.02),
                    girth * 0.35,
                ),
                ("foot", v(side * width, 0.06, top.z), girth * 0.3),
                ("toe", v(side * width, 0.01, top.z + 0.08), girth * 0.25),
            ],
        );
        step_leg(&mut b, [upper, lower, foot], [0.3, 0.2, 0.15], 0.05, phase);
    }
    b.travel = v(0.0, 0.0, 1.2 * body);
    b.bob = (0.015, 2.0);
    b
}
