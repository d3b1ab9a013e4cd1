//! End-to-end tests of the `waferloc` binary on the checked-in `fixtures/` (written by
//! `cargo xtask fixtures`): build from an image and from tiles, info, locate in both formats with
//! priors and overlays, serve, a reader that stops early, and each kind of bad input.

#![allow(clippy::unwrap_used)]

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use serde_json::Value;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_waferloc"))
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

/// A fresh folder for one test's outputs.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("waferloc-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The fixture eye-points with their truth centres (None: off the map).
fn eyes() -> Vec<(PathBuf, Option<[f64; 2]>)> {
    std::fs::read_to_string(fixtures().join("truth.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let t: Value = serde_json::from_str(l).unwrap();
            let centre = t["transform"].as_array().map(|a| {
                let v: Vec<f64> = a.iter().map(|x| x.as_f64().unwrap()).collect();
                [v[0] * 127.5 - v[1] * 127.5 + v[2], v[1] * 127.5 + v[0] * 127.5 + v[3]]
            });
            (fixtures().join(t["file"].as_str().unwrap()), centre)
        })
        .collect()
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "exit {:?}: {}", out.status.code(), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn json_lines(s: &str) -> Vec<Value> {
    s.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn build(dir: &Path) -> PathBuf {
    let map = dir.join("map.wlm");
    ok(&bin()
        .arg("build")
        .arg(fixtures().join("map.png"))
        .arg("-o")
        .arg(&map)
        .args(["--pixel-size-um", "0.5"])
        .output()
        .unwrap());
    map
}

/// Every answer line has BRIEF §4's fields, `found` agrees with `status`, and a found centre is the truth.
fn check_answers(lines: &[Value], truth: &[Option<[f64; 2]>], offset: [f64; 2]) -> usize {
    let mut found = 0;
    for (l, t) in lines.iter().zip(truth) {
        for field in
            ["file", "found", "status", "transform", "center", "angle_deg", "scale", "inliers", "rms_px", "seconds"]
        {
            assert!(l.get(field).is_some(), "missing {field} in {l}");
        }
        assert_eq!(l["found"].as_bool().unwrap(), l["status"] == "found");
        if let Some(c) = l["center"].as_array() {
            let t = t.unwrap_or_else(|| panic!("found an off-map eye-point: {l}"));
            let (x, y) = (c[0].as_f64().unwrap() - offset[0], c[1].as_f64().unwrap() - offset[1]);
            assert!((x - t[0]).hypot(y - t[1]) < 1.0, "{l} vs {t:?}");
            found += 1;
        }
    }
    found
}

#[test]
fn build_info_and_locate_a_batch_in_both_formats_with_priors() {
    let dir = scratch("locate");
    let map = build(&dir);
    let info = ok(&bin().arg("info").arg(&map).output().unwrap());
    assert!(info.contains("1024 × 768 px") && info.contains("format version") && info.contains("source"), "{info}");

    let eyes = eyes();
    // A batch with an unreadable eye-point in it: one line each, in order, the batch goes on.
    let mut cmd = bin();
    cmd.arg("locate").arg(&map);
    for (p, _) in &eyes[..3] {
        cmd.arg(p);
    }
    cmd.arg(dir.join("missing.png"));
    for (p, _) in &eyes[3..] {
        cmd.arg(p);
    }
    let lines = json_lines(&ok(&cmd.arg("--json").output().unwrap()));
    assert_eq!(lines.len(), eyes.len() + 1);
    assert_eq!(lines[3]["status"], "error");
    assert!(lines[3]["error"].as_str().unwrap().contains("missing.png"));
    let mut answers = lines.clone();
    answers.remove(3);
    let truth: Vec<Option<[f64; 2]>> = eyes.iter().map(|e| e.1).collect();
    // Every answer found is right (`check_answers`), and most of the seven on-map eye-points are
    // found. (000000's refinement on the edges moves its corner matches 1.5 times as far as their
    // own fit: refused while corners and edges were taken to disagree beyond 1.3 times, it is
    // answered with the refined pose, within 0.01 px of the truth, since that limit is 4.)
    assert!(check_answers(&answers, &truth, [0.0, 0.0]) >= 5, "{lines:?}");
    assert_eq!(answers[0]["status"], "found", "{lines:?}");

    // A prior that holds the truth keeps the answer; one that excludes it finds nothing.
    let (eye, centre) = (&eyes[1].0, eyes[1].1.unwrap());
    let answer = |args: &[String]| {
        json_lines(&ok(&bin().arg("locate").arg(&map).arg(eye).arg("--json").args(args).output().unwrap()))[0].clone()
    };
    let free = answer(&[]);
    assert_eq!(free["status"], "found");
    let angle = free["angle_deg"].as_f64().unwrap();
    let near = format!("{},{},{},{}", centre[0] - 50.0, centre[1] - 50.0, centre[0] + 50.0, centre[1] + 50.0);
    let with = answer(&[
        "--region".into(),
        near,
        format!("--angle-deg={}±3", angle + 1.0),
        "--scale".into(),
        "0.9+-0.05".into(),
    ]);
    assert_eq!(with["status"], "found", "{with}");
    let wrong = answer(&[format!("--angle-deg={}±10", angle + 90.0)]);
    assert_eq!(wrong["status"], "not_found", "{wrong}");

    // Screening candidates before verification answers the same batch as well.
    let mut cmd = bin();
    cmd.arg("locate").arg(&map).args(["--json", "--screen", "48"]);
    for (p, _) in &eyes {
        cmd.arg(p);
    }
    let screened = json_lines(&ok(&cmd.output().unwrap()));
    assert!(check_answers(&screened, &truth, [0.0, 0.0]) >= 4, "{screened:?}");

    // So does reading the eye-points unsharpened.
    let mut cmd = bin();
    cmd.arg("locate").arg(&map).args(["--json", "--no-sharpen"]);
    for (p, _) in &eyes {
        cmd.arg(p);
    }
    let plain = json_lines(&ok(&cmd.output().unwrap()));
    assert!(check_answers(&plain, &truth, [0.0, 0.0]) >= 4, "{plain:?}");

    // The readable table.
    let table = ok(&bin().arg("locate").arg(&map).arg(&eyes[0].0).arg(&eyes[1].0).output().unwrap());
    assert!(table.lines().count() == 3 && table.contains("status") && table.contains("found"), "{table}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn tiles_build_a_registered_map_that_locates_like_the_image() {
    let dir = scratch("tiles");
    let map = dir.join("tiles.wlm");
    let out = bin()
        .arg("build")
        .arg("--tiles")
        .arg(fixtures().join("tiles/tiles.json"))
        .arg("-o")
        .arg(&map)
        .output()
        .unwrap();
    ok(&out);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("4 tiles") && log.contains("residuals") && log.contains("cover"), "{log}");
    let info = ok(&bin().arg("info").arg(&map).output().unwrap());
    assert!(info.contains("4 tiles") && info.contains("0.5 µm"), "{info}");
    // The map's frame is the stage's, corrected: off the truth by the mean stage error, which
    // registration cannot see.
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("tiles/tiles.json")).unwrap()).unwrap();
    let truth: Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("tiles/truth.json")).unwrap()).unwrap();
    let mean = |k: &str| {
        let (m, t) = (manifest["tiles"].as_array().unwrap(), truth["tiles"].as_array().unwrap());
        m.iter().zip(t).map(|(a, b)| a[k].as_f64().unwrap() - b[k].as_f64().unwrap()).sum::<f64>() / m.len() as f64
    };
    let eyes = eyes();
    let mut cmd = bin();
    cmd.arg("locate").arg(&map).arg("--json");
    for (p, _) in &eyes {
        cmd.arg(p);
    }
    let lines = json_lines(&ok(&cmd.output().unwrap()));
    let truth: Vec<Option<[f64; 2]>> = eyes.iter().map(|e| e.1).collect();
    assert!(check_answers(&lines, &truth, [mean("x"), mean("y")]) >= 4, "{lines:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn overlays_are_written_for_every_answer() {
    let dir = scratch("overlay");
    let map = build(&dir);
    let pictures = dir.join("pictures");
    let eyes = eyes();
    let mut cmd = bin();
    cmd.arg("locate").arg(&map).arg("--json").arg("--overlay").arg(&pictures);
    for (p, _) in &eyes {
        cmd.arg(p);
    }
    let lines = json_lines(&ok(&cmd.output().unwrap()));
    for l in &lines {
        let p = PathBuf::from(l["overlay"].as_str().unwrap_or_else(|| panic!("no overlay in {l}")));
        let img = image::open(&p).unwrap();
        assert!(img.width() > 900 && img.height() > 400, "{}", p.display());
    }
    // A map file whose source image is gone: a clear error before the batch, unless --map-image.
    let moved = dir.join("moved.png");
    std::fs::copy(fixtures().join("map.png"), &moved).unwrap();
    let map2 = dir.join("map2.wlm");
    ok(&bin().arg("build").arg(&moved).arg("-o").arg(&map2).output().unwrap());
    std::fs::remove_file(&moved).unwrap();
    let out = bin().arg("locate").arg(&map2).arg(&eyes[0].0).arg("--overlay").arg(&pictures).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--map-image"));
    let out = bin()
        .arg("locate")
        .arg(&map2)
        .arg(&eyes[1].0)
        .arg("--overlay")
        .arg(&pictures)
        .arg("--map-image")
        .arg(fixtures().join("map.png"))
        .arg("--json")
        .output()
        .unwrap();
    assert!(json_lines(&ok(&out))[0]["overlay"].is_string());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn serve_answers_each_request_line_and_survives_bad_ones() {
    let dir = scratch("serve");
    let map = build(&dir);
    let eyes = eyes();
    let mut child = bin().arg("serve").arg(&map).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().unwrap();
    {
        let stdin = child.stdin.as_mut().unwrap();
        let e = |i: usize| eyes[i].0.display().to_string();
        writeln!(stdin, "{}", serde_json::json!({"eye": e(1), "id": 1})).unwrap();
        writeln!(stdin, "not json").unwrap();
        writeln!(stdin).unwrap();
        writeln!(
            stdin,
            "{}",
            serde_json::json!({"eye": e(2), "id": "two", "angle_deg": [0.0, 360.0], "scale": "1.1±0.2"})
        )
        .unwrap();
        writeln!(stdin, "{}", serde_json::json!({"eye": "nowhere.png", "id": 3})).unwrap();
        writeln!(stdin, "{}", serde_json::json!({"eye": e(1), "id": 4, "region": [0.0, 0.0, 10.0, 10.0]})).unwrap();
        writeln!(stdin, "{}", serde_json::json!({"eye": e(1), "id": 5, "scale": "1±-1"})).unwrap();
    }
    let out = child.wait_with_output().unwrap();
    let lines = json_lines(&ok(&out));
    assert_eq!(lines.len(), 6, "{lines:?}");
    assert_eq!((lines[0]["id"].as_i64(), lines[0]["status"].as_str()), (Some(1), Some("found")));
    assert_eq!(lines[1]["status"], "error");
    assert_eq!(lines[2]["id"], "two");
    assert_eq!(lines[3]["status"], "error");
    assert!(lines[3]["error"].as_str().unwrap().contains("nowhere.png"));
    assert_eq!(lines[4]["status"], "not_found", "a region that excludes the truth: {}", lines[4]);
    assert_eq!(lines[5]["status"], "error");
    let truth: Vec<Option<[f64; 2]>> = vec![eyes[1].1, eyes[2].1];
    check_answers(&[lines[0].clone(), lines[2].clone()], &truth, [0.0, 0.0]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_reader_that_stops_early_is_no_error() {
    let dir = scratch("pipe");
    let map = build(&dir);
    let eyes: Vec<PathBuf> = eyes().into_iter().map(|(e, _)| e).collect();
    for args in [vec!["info".into(), map.clone()], [vec!["locate".into(), map.clone()], eyes].concat()] {
        let mut child = bin().args(&args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        // The reader is gone before the first line is written: loading the map takes longer.
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success() && err.is_empty(), "{args:?}: exit {:?}: {err}", out.status.code());
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_inputs_exit_2_with_a_message_naming_the_problem() {
    let dir = scratch("bad");
    let map = build(&dir);
    let eye = eyes()[0].0.clone();
    let bytes = std::fs::read(&map).unwrap();
    let with = |f: &dyn Fn(&mut Vec<u8>)| {
        let mut b = bytes.clone();
        f(&mut b);
        b
    };
    let map_cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("png.wlm", std::fs::read(fixtures().join("map.png")).unwrap(), "not a waferloc map file"),
        ("empty.wlm", Vec::new(), "not a waferloc map file"),
        ("trunc.wlm", bytes[..bytes.len() / 3].to_vec(), "truncated"),
        (
            "flip.wlm",
            with(&|b| {
                let n = b.len() - 10;
                b[n] ^= 1;
            }),
            "corrupt",
        ),
        ("version.wlm", with(&|b| b[8] = 99), "version 99"),
        ("hostile.wlm", with(&|b| b[12..20].copy_from_slice(&u64::MAX.to_le_bytes())), "truncated"),
    ];
    for (name, data, want) in map_cases {
        let p = dir.join(name);
        std::fs::write(&p, data).unwrap();
        for sub in ["locate", "info", "serve"] {
            let mut cmd = bin();
            cmd.arg(sub).arg(&p);
            if sub == "locate" {
                cmd.arg(&eye);
            }
            let out = cmd.stdin(Stdio::null()).output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(out.status.code() == Some(2) && err.contains(want) && err.contains(name), "{sub} {name}: {err}");
        }
    }
    let manifest = dir.join("tiles.json");
    std::fs::write(&manifest, r#"{"pixel_size_um": 0.5, "tiles": [{"file": "gone.png", "x": 0, "y": 0}]}"#).unwrap();
    let bad_manifest = dir.join("bad.json");
    std::fs::write(&bad_manifest, "{\"tiles\": 3}").unwrap();
    let arg_cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec![
                "locate".into(),
                map.display().to_string(),
                eye.display().to_string(),
                "--region".into(),
                "1,2,nan,4".into(),
            ],
            "region",
        ),
        (
            vec![
                "locate".into(),
                map.display().to_string(),
                eye.display().to_string(),
                "--region".into(),
                "9,9,1,1".into(),
            ],
            "X0 ≤ X1",
        ),
        (
            vec![
                "locate".into(),
                map.display().to_string(),
                eye.display().to_string(),
                "--angle-deg".into(),
                "5±x".into(),
            ],
            "angle-deg",
        ),
        (
            vec!["locate".into(), map.display().to_string(), eye.display().to_string(), "--bases".into(), "0".into()],
            "bases",
        ),
        (
            vec![
                "build".into(),
                dir.join("nothing.png").display().to_string(),
                "-o".into(),
                dir.join("x.wlm").display().to_string(),
            ],
            "nothing.png",
        ),
        (
            vec![
                "build".into(),
                fixtures().join("map.png").display().to_string(),
                "-o".into(),
                dir.join("x.wlm").display().to_string(),
                "--pixel-size-um".into(),
                "-1".into(),
            ],
            "pixel-size-um",
        ),
        (
            vec![
                "build".into(),
                "--tiles".into(),
                manifest.display().to_string(),
                "-o".into(),
                dir.join("x.wlm").display().to_string(),
            ],
            "gone.png",
        ),
        (
            vec![
                "build".into(),
                "--tiles".into(),
                bad_manifest.display().to_string(),
                "-o".into(),
                dir.join("x.wlm").display().to_string(),
            ],
            "manifest",
        ),
        (vec!["build".into(), "-o".into(), dir.join("x.wlm").display().to_string()], "required"),
    ];
    for (args, want) in arg_cases {
        let out = bin().args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.code() == Some(2) && err.contains(want), "{args:?}: {err}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
