//! The `vips-rig` inspect CLI on files it writes to a temporary folder.

mod import_util;

use std::process::Command;

use import_util::reference_rig;

fn vips_rig() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vips-rig"))
}

#[test]
fn inspect_prints_the_summary_as_json() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("ref.glb");
    std::fs::write(&file, reference_rig().to_glb()).unwrap();
    let out = vips_rig()
        .arg("inspect")
        .arg(&file)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["joints"], 4);
    assert_eq!(v["model_nodes"], 3);
    assert_eq!(
        v["dropped_control_bones"],
        serde_json::json!(["Ctrl (node 5)"])
    );
    assert_eq!(v["clips"], serde_json::json!([["Bend", 11]]));
    assert_eq!(v["total_frames"], 11);
    assert_eq!(v["hierarchy"][0], "[1] Hips");

    let text = vips_rig()
        .arg("inspect")
        .arg(&file)
        .args(["--fps", "20"])
        .output()
        .unwrap();
    let text = String::from_utf8(text.stdout).unwrap();
    assert!(text.contains("Bend: 21 frames"), "{text}");
    assert!(
        text.contains("dropped control bones: Ctrl (node 5)"),
        "{text}"
    );
}

#[test]
fn inspect_all_counts_clean_warned_and_failed_files() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("a.glb"), reference_rig().to_glb()).unwrap();
    let mut posed = reference_rig();
    posed.nodes[2]["rotation"] = serde_json::json!([0.0, 0.0, 0.258819, 0.9659258]);
    std::fs::write(dir.path().join("b.gltf"), posed.to_json()).unwrap();
    std::fs::write(dir.path().join("c.glb"), b"glTF\x02\0\0\0\x10\0\0\0junk").unwrap();
    let out = vips_rig()
        .arg("inspect-all")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("3 files in"), "{text}");
    assert!(
        text.contains("1 clean, 1 with warnings, 1 failed"),
        "{text}"
    );
    assert!(text.contains("warning rest_ne_bind: 1 files"), "{text}");
    assert!(text.contains("c.glb: malformed GLB"), "{text}");
}
