//! Node features from joint names (DESIGN.md §1: "joint names are optional extra input that
//! training sometimes drops").
//!
//! Rig authors name joints by body part ("FrontUpLeg.L", "mixamorig:LeftForeArm", "Tail3"),
//! and those parts mean the same across skeleton families: a leg is a leg on a horse and on
//! a dinosaur. That is the cross-family correspondence the paper gets from Diff3f's semantic
//! features. A name becomes a multi-hot vector over a fixed vocabulary of body parts and
//! position words, a signed side (+1 left, −1 right) and a flag saying whether any word was
//! recognised. Unnamed or unrecognised joints (auto-rigs, "Bone.012") get zeros.

/// Number of name feature values per node.
pub const NAME_DIM: usize = 21;

/// Slot of the signed side: +1 left, −1 right, 0 neither.
pub const SIDE: usize = 19;

/// Slot of the flag set when the name held at least one recognised word.
pub const KNOWN: usize = 20;

/// Vocabulary: (slot, words). A word of three letters or fewer only matches where it starts
/// what is left of a token once longer words are blanked ("upleg", "backleg"), never inside
/// another word ("cup").
const VOCABULARY: &[(usize, &[&str])] = &[
    (
        0,
        &[
            "head", "skull", "face", "jaw", "mouth", "eye", "ear", "nose", "tongue", "brow",
            "beak", "teeth", "tooth", "horn", "antenna", "lip", "chin", "cheek",
        ],
    ),
    (1, &["neck"]),
    (
        2,
        &[
            "spine", "chest", "torso", "body", "abdomen", "thorax", "belly", "ribs", "waist",
            "stomach", "trunk",
        ],
    ),
    (3, &["hips", "hip", "pelvis", "root", "cog", "main"]),
    (4, &["tail"]),
    (5, &["arm", "shoulder", "clavicle", "collar", "elbow"]),
    (6, &["hand", "wrist", "palm", "fist", "claw"]),
    (
        7,
        &[
            "finger", "thumb", "index", "middle", "ring", "pinky", "digit",
        ],
    ),
    (8, &["leg", "thigh", "knee", "calf", "shin"]),
    (
        9,
        &[
            "foot", "feet", "toe", "toes", "ankle", "heel", "paw", "hoof",
        ],
    ),
    (10, &["wing", "feather"]),
    (11, &["fin", "flipper"]),
    (
        12,
        &[
            "gun", "weapon", "sword", "slot", "prop", "shield", "tank", "track", "lever",
        ],
    ),
    (13, &["front", "fore"]),
    (14, &["back", "hind", "rear"]),
    (15, &["upper", "up", "top"]),
    (16, &["lower", "low", "bottom"]),
    (17, &["mid"]),
    (18, &["ik", "pole", "target", "ctrl", "control"]),
];

/// Tokens that name the rig, not a body part ("Armature" is not an arm).
const IGNORED: &[&str] = &["armature", "skeleton", "bone", "bones", "joint", "rig"];

/// Longest name considered; longer names are cut (a name is a label, not a document).
const MAX_NAME_BYTES: usize = 256;

/// The name feature vector of one joint name.
pub fn name_features(name: &str) -> [f32; NAME_DIM] {
    let mut out = [0f32; NAME_DIM];
    let mut side = 0f32;
    let mut known = false;
    for token in tokens(name) {
        match token.as_str() {
            "l" | "left" => {
                side = 1.0;
                known = true;
                continue;
            }
            "r" | "right" => {
                side = -1.0;
                known = true;
                continue;
            }
            t if IGNORED.contains(&t) => continue,
            _ => {}
        }
        // "LeftArm" splits at the case change; "leftarm" does not, so strip the side words.
        let mut rest = token.clone();
        for (word, s) in [("left", 1.0), ("right", -1.0)] {
            if let Some(r) = rest.strip_prefix(word) {
                side = s;
                known = true;
                rest = r.to_string();
            }
        }
        for slot in match_words(&rest) {
            out[slot] = 1.0;
            known = true;
        }
    }
    out[SIDE] = side;
    out[KNOWN] = f32::from(u8::from(known));
    out
}

/// Lower-case alphabetic tokens: split at every non-letter (digits, '.', '_', ':', spaces)
/// and at each lower-to-upper case change.
fn tokens(name: &str) -> Vec<String> {
    let name = match name.char_indices().nth(MAX_NAME_BYTES) {
        Some((i, _)) => &name[..i],
        None => name,
    };
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut prev_lower = false;
    for c in name.chars() {
        if !c.is_ascii_alphabetic() {
            if !cur.is_empty() {
                out.push(std::mem::take(&mut cur));
            }
            prev_lower = false;
            continue;
        }
        if c.is_ascii_uppercase() && prev_lower && !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
        prev_lower = c.is_ascii_lowercase();
        cur.push(c.to_ascii_lowercase());
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// The vocabulary slots whose words occur in `token`, longest words first; a matched word is
/// blanked out so that its parts do not match again ("forearm" is not an "ear"). Passes repeat
/// until nothing more matches, since blanking a word can free a short one ("upleg": "up"
/// first, then "leg").
fn match_words(token: &str) -> Vec<usize> {
    let mut words: Vec<(usize, &str)> = VOCABULARY
        .iter()
        .flat_map(|(slot, ws)| ws.iter().map(move |w| (*slot, *w)))
        .collect();
    words.sort_by(|a, b| b.1.len().cmp(&a.1.len()).then(a.1.cmp(b.1)));
    let mut left: Vec<u8> = token.bytes().collect();
    let mut slots = Vec::new();
    loop {
        let mut changed = false;
        for &(slot, word) in &words {
            let w = word.as_bytes();
            let Some(at) = find_word(&left, w) else {
                continue;
            };
            left[at..at + w.len()].fill(b' ');
            changed = true;
            if !slots.contains(&slot) {
                slots.push(slot);
            }
        }
        if !changed {
            return slots;
        }
    }
}

/// Where `word` occurs in `hay` (blanks mark what already matched); a word of three letters or
/// fewer only where it starts what is left ("upleg", not "cup").
fn find_word(hay: &[u8], word: &[u8]) -> Option<usize> {
    if word.is_empty() || word.len() > hay.len() {
        return None;
    }
    (0..=hay.len() - word.len()).find(|&at| {
        &hay[at..at + word.len()] == word && (word.len() > 3 || at == 0 || hay[at - 1] == b' ')
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slots(name: &str) -> Vec<usize> {
        let f = name_features(name);
        (0..SIDE).filter(|&k| f[k] != 0.0).collect()
    }

    #[test]
    fn body_parts_and_position_words_are_recognised() {
        assert_eq!(slots("FrontUpLeg.L"), vec![8, 13, 15]);
        assert_eq!(name_features("FrontUpLeg.L")[SIDE], 1.0);
        assert_eq!(slots("BackLowLeg.R"), vec![8, 14, 16]);
        assert_eq!(name_features("BackLowLeg.R")[SIDE], -1.0);
        assert_eq!(slots("Tail3"), vec![4]);
        assert_eq!(slots("Neck"), vec![1]);
        assert_eq!(slots("Head2"), vec![0]);
        assert_eq!(slots("Wing1.L"), vec![10]);
        assert_eq!(slots("IKBackLeg.L"), vec![8, 14, 18]);
    }

    #[test]
    fn compounds_and_prefixes_split() {
        // Mixamo: a namespace prefix and the side fused into the word.
        assert_eq!(slots("mixamorig:LeftForeArm"), vec![5, 13]);
        assert_eq!(name_features("mixamorig:LeftForeArm")[SIDE], 1.0);
        assert_eq!(name_features("mixamorig:RightHandIndex1")[SIDE], -1.0);
        assert_eq!(slots("mixamorig:RightHandIndex1"), vec![6, 7]);
        // Lower-case compounds read like their camel-case forms; a matched word's letters
        // do not match again.
        assert_eq!(slots("upperarm_l"), slots("UpperArm.L"));
        assert_eq!(slots("upperarm_l"), vec![5, 15]);
        assert_eq!(slots("forearm"), vec![5, 13]);
        assert_eq!(slots("leftupleg"), vec![8, 15]);
        assert_eq!(slots("Eyebrow.R"), vec![0]);
        assert_eq!(name_features("leftupleg")[SIDE], 1.0);
    }

    #[test]
    fn short_words_do_not_match_inside_other_words() {
        // "cup" holds "up", "elbow" holds "low", "flipper" holds "lip".
        assert_eq!(slots("cup"), Vec::<usize>::new());
        assert_eq!(slots("Elbow"), vec![5]);
        assert_eq!(slots("Flipper.L"), vec![11]);
    }

    #[test]
    fn unnamed_or_unknown_joints_are_zero() {
        for name in ["", "Bone.012", "joint_7", "Armature", "zzz"] {
            assert_eq!(name_features(name), [0.0; NAME_DIM], "{name}");
        }
        assert_eq!(name_features("Neck")[KNOWN], 1.0);
    }

    #[test]
    fn long_names_are_cut_without_panicking() {
        let long = "Leg".repeat(10_000) + "ü";
        assert_eq!(name_features(&long)[8], 1.0);
        let multibyte = "ü".repeat(1000);
        assert_eq!(name_features(&multibyte), [0.0; NAME_DIM]);
    }
}
