//! Fuzz-style robustness test: no input may make `import_rig` panic.
//!
//! 12,000 reproducible cases (ChaCha8, fixed seed): arbitrary bytes, GLB-looking and
//! JSON-looking garbage, and mutations of valid rigs, a Draco-compressed one among them (bit flips, byte stores, truncations,
//! splices between seeds, and number replacements inside the JSON, which reach past the JSON
//! parser into the skeleton, mesh and animation code). Each case runs under `catch_unwind`;
//! a panic is reported with the case index and kind so it can be replayed with `case(i)`.

mod import_util;

use std::panic::{AssertUnwindSafe, catch_unwind};

use import_util::*;
use models::rig::import::{ImportOptions, import_rig};
use models::rig::procedural::{self, Creature};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

const SEED: u64 = 0x5EED_2026;
/// Cases in CI; `VIPS_FUZZ_CASES` runs more (a longer local search).
const CASES: usize = 12_000;

/// Valid inputs to mutate: the reference rig and variants that reach other code paths, each as
/// GLB and as JSON with a data: URI, and two procedural creatures as the exporter writes them.
fn seeds() -> Vec<Vec<u8>> {
    let mut variants = vec![reference_rig()];

    let mut cubic = reference_rig();
    let t = cubic.push_f32(&[0.0, 0.5, 1.0], "SCALAR");
    let v: Vec<f32> = (0..9).flat_map(|k| [k as f32 * 0.1, 1.0, 0.0]).collect();
    let o = cubic.push_f32(&v, "VEC3");
    let st = cubic.push_f32(&[0.0, 1.0], "SCALAR");
    let sv = cubic.push_f32(&[1.0, 1.0, 1.0, 1.5, 1.0, 1.0], "VEC3");
    cubic.animations.push(json!({"name": "Mix", "samplers": [
        {"input": t, "output": o, "interpolation": "CUBICSPLINE"},
        {"input": st, "output": sv, "interpolation": "STEP"}],
        "channels": [{"sampler": 0, "target": {"node": HEAD, "path": "translation"}},
                     {"sampler": 1, "target": {"node": ARMATURE, "path": "scale"}}]}));
    variants.push(cubic);

    let mut multi = reference_rig();
    let pos = multi.push_f32(&[0.0, 2.0, 0.0, 0.1, 2.0, 0.0, 0.0, 2.1, 0.0], "VEC3");
    let jn = multi.push_u16(&[1, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0], "VEC4", false);
    let wt = multi.push_u8(&[255, 0, 0, 0, 128, 127, 0, 0, 0, 255, 0, 0], "VEC4", true);
    multi.skins.push(json!({"joints": [HIPS, HEAD]}));
    multi.meshes.push(json!({"primitives": [{"attributes": {"POSITION": pos, "JOINTS_0": jn, "WEIGHTS_0": wt}, "mode": 5}]}));
    let rigid = multi.push_f32(&[0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.1, 0.0], "VEC3");
    multi
        .meshes
        .push(json!({"primitives": [{"attributes": {"POSITION": rigid}}]}));
    multi.nodes[ARMATURE]["children"] = json!([HIPS, BODY, 6]);
    multi.nodes[CTRL]["children"] = json!([7]);
    multi
        .nodes
        .push(json!({"name": "Hat", "mesh": 1, "skin": 1}));
    multi
        .nodes
        .push(json!({"name": "Gun", "mesh": 2, "matrix": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0.5,1]}));
    variants.push(multi);

    let mut out: Vec<Vec<u8>> = variants
        .iter()
        .flat_map(|g| [g.to_glb(), g.to_json()])
        .collect();
    // Exporter-written procedural creatures (the smallest two, to keep cases fast).
    for kind in [Creature::Snake, Creature::Bird] {
        out.push(procedural::glb(kind, 1).expect("procedural export"));
    }
    // A Draco-compressed creature: mutations reach the Draco decoder and the checks after it.
    let snake = procedural::glb(Creature::Snake, 1).expect("procedural export");
    out.push(import_util::draco::dracoify(&snake, Some(11)));
    out
}

/// Byte values that tend to hit edge cases in lengths, counts and floats.
const SPECIAL: [u8; 8] = [0x00, 0xFF, 0x7F, 0x80, 0x01, 0xFE, 0x7F, 0xC0];

/// Numbers to write into JSON in place of existing ones.
const NUMBERS: [&str; 14] = [
    "0",
    "1",
    "-1",
    "2",
    "3",
    "4",
    "7",
    "255",
    "65535",
    "4294967295",
    "1e39",
    "-0.0",
    "0.5",
    "99999999999",
];

fn mutate_numbers(rng: &mut ChaCha8Rng, text: &[u8]) -> Vec<u8> {
    // Positions of the JSON numbers (runs of digits not inside a base64 payload).
    let payload = text.windows(7).position(|w| w == b"base64,");
    let mut spans = Vec::new();
    let mut i = 0;
    while i < text.len() {
        if text[i].is_ascii_digit() && payload.is_none_or(|p| i < p) {
            let s = i;
            while i < text.len()
                && (text[i].is_ascii_digit()
                    || text[i] == b'.'
                    || text[i] == b'e'
                    || text[i] == b'-')
            {
                i += 1;
            }
            spans.push((s, i));
        } else {
            i += 1;
        }
    }
    let mut out = text.to_vec();
    if spans.is_empty() {
        return out;
    }
    let n = rng.random_range(1..=3);
    for _ in 0..n {
        let (s, e) = spans[rng.random_range(0..spans.len())];
        if e > out.len() {
            continue;
        }
        let num = NUMBERS[rng.random_range(0..NUMBERS.len())].as_bytes();
        out.splice(s..e, num.iter().copied());
        // Later spans may have shifted; stop after one edit in most cases.
        if rng.random_bool(0.7) {
            break;
        }
    }
    out
}

/// For GLB seeds, number mutation goes through the JSON chunk and repacks the container.
fn mutate_glb_json(rng: &mut ChaCha8Rng, glb_bytes: &[u8]) -> Vec<u8> {
    let json_len =
        u32::from_le_bytes([glb_bytes[12], glb_bytes[13], glb_bytes[14], glb_bytes[15]]) as usize;
    let json = &glb_bytes[20..20 + json_len];
    let bin_start = 20 + json_len + 8;
    let bin = &glb_bytes[bin_start..];
    glb(&mutate_numbers(rng, json), bin)
}

/// Builds case `i`: its bytes and a label for reports.
fn case(i: usize, seeds: &[Vec<u8>]) -> (Vec<u8>, &'static str) {
    let mut rng = ChaCha8Rng::seed_from_u64(SEED ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let seed = &seeds[rng.random_range(0..seeds.len())];
    let kind = rng.random_range(0..100);
    match kind {
        0..=9 => {
            let mut b = vec![0u8; rng.random_range(0..256)];
            rng.fill(&mut b[..]);
            (b, "random bytes")
        }
        10..=14 => {
            let mut b = vec![0u8; rng.random_range(12..128)];
            rng.fill(&mut b[..]);
            b[..4].copy_from_slice(b"glTF");
            if rng.random_bool(0.7) {
                b[4..8].copy_from_slice(&2u32.to_le_bytes());
            }
            if rng.random_bool(0.5) {
                let n = b.len() as u32;
                b[8..12].copy_from_slice(&n.to_le_bytes());
            }
            (b, "glb-like garbage")
        }
        15..=19 => {
            let mut b = b"{\"nodes\":[{\"children\":[".to_vec();
            let tail: Vec<u8> = (0..rng.random_range(0..64))
                .map(|_| b"0123456789,[]{}\":ae-."[rng.random_range(0..21)])
                .collect();
            b.extend(tail);
            (b, "json-like garbage")
        }
        20..=39 => {
            let mut b = seed.clone();
            for _ in 0..rng.random_range(1..=8) {
                let at = rng.random_range(0..b.len());
                b[at] ^= 1 << rng.random_range(0..8);
            }
            (b, "bit flips")
        }
        40..=49 => {
            let mut b = seed.clone();
            for _ in 0..rng.random_range(1..=4) {
                let at = rng.random_range(0..b.len());
                b[at] = SPECIAL[rng.random_range(0..SPECIAL.len())];
            }
            (b, "byte stores")
        }
        50..=59 => {
            let cut = rng.random_range(0..seed.len());
            (seed[..cut].to_vec(), "truncation")
        }
        60..=69 => {
            let other = &seeds[rng.random_range(0..seeds.len())];
            let a = rng.random_range(0..seed.len());
            let b0 = rng.random_range(0..other.len());
            let len = rng.random_range(1..=64.min(other.len() - b0));
            let mut b = seed[..a].to_vec();
            b.extend_from_slice(&other[b0..b0 + len]);
            if rng.random_bool(0.5) {
                b.extend_from_slice(&seed[(a + len).min(seed.len())..]);
            } else {
                b.extend_from_slice(&seed[a..]);
            }
            (b, "splice")
        }
        _ => {
            if seed.starts_with(b"glTF") {
                (mutate_glb_json(&mut rng, seed), "json numbers (glb)")
            } else {
                (mutate_numbers(&mut rng, seed), "json numbers")
            }
        }
    }
}

#[test]
fn no_input_panics() {
    let seeds = seeds();
    for s in &seeds {
        import_rig(s, "seed", &ImportOptions::default()).expect("seeds are valid rigs");
    }
    let opts = ImportOptions::default();
    let cases = std::env::var("VIPS_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(CASES)
        .max(CASES);
    let mut panics = Vec::new();
    let (mut ok, mut err) = (0usize, 0usize);
    for i in 0..cases {
        let (bytes, kind) = case(i, &seeds);
        match catch_unwind(AssertUnwindSafe(|| import_rig(&bytes, "fuzz", &opts))) {
            Ok(Ok(_)) => ok += 1,
            Ok(Err(e)) => {
                // Every error renders to a message.
                assert!(!e.to_string().is_empty());
                err += 1;
            }
            Err(_) => panics.push(format!("case {i} ({kind}, {} bytes)", bytes.len())),
        }
    }
    eprintln!(
        "fuzz: {cases} cases, {ok} imported, {err} refused, {} panicked",
        panics.len()
    );
    assert!(
        panics.is_empty(),
        "panics (replay with case(i, &seeds())): {panics:#?}"
    );
    // The mutations must reach the importer's later stages, not only the container checks.
    assert!(
        ok > cases / 20,
        "only {ok} mutated inputs imported; the mutations are too blunt"
    );
}
