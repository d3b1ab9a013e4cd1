//! End-to-end tests of the `waferloc` binary on a small synthetic wafer written to a temp folder.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use waferloc_synth::{SynthConfig, VariationConfig, VariationKind, Wafer};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_waferloc"))
}

fn save(path: &Path, w: u32, h: u32, px: Vec<u8>) {
    image::GrayImage::from_raw(w, h, px).expect("size").save(path).expect("write png");
}

/// An eye-point file with its truth transform.
type Eye = (PathBuf, Option<[f64; 4]>);

fn dataset() -> (PathBuf, Vec<Eye>) {
    let dir = std::env::temp_dir().join(format!("waferloc-cli-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let v =
        VariationConfig { enabled: vec![VariationKind::Rotation, VariationKind::Inversion], ..VariationConfig::full() };
    let wafer = Wafer::new(SynthConfig { seed: 5, map_size: (1024, 1024), variation: v, ..SynthConfig::default() });
    save(&dir.join("map.png"), 1024, 1024, wafer.render_map(0, 0, 1024, 1024));
    let eyes = (0..6)
        .map(|i| {
            let e = wafer.eye_point(i);
            let p = dir.join(format!("eye{i}.png"));
            save(&p, e.width, e.height, e.pixels);
            (p, e.truth.transform)
        })
        .collect();
    (dir, eyes)
}

#[test]
fn build_info_locate_and_bad_inputs() {
    let (dir, eyes) = dataset();
    let map = dir.join("map.wlm");
    let out = bin()
        .args(["build"])
        .arg(dir.join("map.png"))
        .arg("-o")
        .arg(&map)
        .args(["--pixel-size-um", "0.5"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let out = bin().arg("info").arg(&map).output().unwrap();
    let info = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && info.contains("1024 × 1024 px") && info.contains("format version"), "{info}");

    // A batch with an unreadable eye-point in it: one line each, in order, the batch goes on.
    let mut cmd = bin();
    cmd.arg("locate").arg(&map);
    for (p, _) in &eyes[..3] {
        cmd.arg(p);
    }
    cmd.arg(dir.join("missing.png")).arg(&eyes[3].0).arg("--json");
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 5);
    assert_eq!(lines[3]["status"], "error");
    assert!(lines[3]["error"].as_str().unwrap().contains("missing.png"));
    let order = [0, 1, 2, 4];
    for (k, &i) in [0usize, 1, 2, 3].iter().zip(&order) {
        let l = &lines[i];
        for field in
            ["file", "found", "status", "transform", "center", "angle_deg", "scale", "inliers", "rms_px", "seconds"]
        {
            assert!(l.get(field).is_some(), "missing {field} in {l}");
        }
        assert_eq!(l["found"].as_bool().unwrap(), l["status"] == "found");
        if let (Some(c), Some(t)) = (l["center"].as_array(), eyes[*k].1) {
            let truth = [t[0] * 127.5 - t[1] * 127.5 + t[2], t[1] * 127.5 + t[0] * 127.5 + t[3]];
            let (x, y) = (c[0].as_f64().unwrap(), c[1].as_f64().unwrap());
            assert!((x - truth[0]).hypot(y - truth[1]) < 2.0, "{l} vs {truth:?}");
        }
    }
    assert!(lines.iter().filter(|l| l["status"] == "found").count() >= 2, "{lines:?}");

    // The readable table.
    let out = bin().arg("locate").arg(&map).arg(&eyes[0].0).output().unwrap();
    assert!(out.status.success() && String::from_utf8_lossy(&out.stdout).contains("status"));

    // Bad map files: a clear message naming the file and a non-zero exit.
    let bytes = std::fs::read(&map).unwrap();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("png.wlm", std::fs::read(dir.join("map.png")).unwrap(), "not a waferloc map file"),
        ("trunc.wlm", bytes[..bytes.len() / 3].to_vec(), "truncated"),
        (
            "flip.wlm",
            {
                let mut b = bytes.clone();
                let n = b.len() - 10;
                b[n] ^= 1;
                b
            },
            "corrupt",
        ),
    ];
    for (name, data, want) in cases {
        let p = dir.join(name);
        std::fs::write(&p, data).unwrap();
        let out = bin().arg("locate").arg(&p).arg(&eyes[0].0).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(want) && err.contains(name), "{name}: {err}");
    }
    let out = bin().arg("locate").arg(&map).arg(&eyes[0].0).args(["--region", "1,2,nan,4"]).output().unwrap();
    assert!(!out.status.success());
    let out = bin().arg("build").arg(dir.join("nothing.png")).arg("-o").arg(dir.join("x.wlm")).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("nothing.png"));
    std::fs::remove_dir_all(&dir).ok();
}
