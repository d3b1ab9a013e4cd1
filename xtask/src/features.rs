//! `cargo xtask features`: repeatability and accuracy of the corner detector per variation.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use rayon::prelude::*;
use waferloc_features::{detect_corners, Corner, DetectorConfig, GrayImage};
use waferloc_synth::{Pose, SynthConfig, VariationConfig, VariationKind, Wafer};

use crate::report;

/// One row of the table.
pub struct Row {
    name: String,
    eyes: usize,
    map_corners: usize,
    repeated: usize,
    median_error_px: f64,
    p90_error_px: f64,
}

/// The map px → eye px inverse of a similarity `[a, b, tx, ty]`.
pub fn to_eye(t: [f64; 4], p: [f64; 2]) -> [f64; 2] {
    let [a, b, tx, ty] = t;
    let s2 = a * a + b * b;
    let (dx, dy) = (p[0] - tx, p[1] - ty);
    [(a * dx + b * dy) / s2, (-b * dx + a * dy) / s2]
}

fn measure(name: &str, variation: VariationConfig, seed: u64, eyes: u64, cfg: &DetectorConfig) -> Result<Row> {
    let synth =
        SynthConfig { seed, map_size: (2048, 2048), negative_fraction: 0.0, variation, ..SynthConfig::default() };
    let wafer = Wafer::new(synth);
    let per_eye: Vec<(usize, usize, Vec<f64>)> = (0..eyes)
        .into_par_iter()
        .map(|i| -> Result<_> {
            let eye = wafer.eye_point(i);
            let Some(t) = eye.truth.transform else { return Ok((0, 0, Vec::new())) };
            let pose = Pose { a: t[0], b: t[1], tx: t[2], ty: t[3] };
            let s = pose.scale();
            let fp = pose.footprint(eye.width, eye.height).grown(24.0);
            let (x0, y0) = (fp.x0.max(0.0).floor() as u32, fp.y0.max(0.0).floor() as u32);
            let (mw, mh) = wafer.config().map_size;
            let (x1, y1) = ((fp.x1.ceil() as u32).min(mw), (fp.y1.ceil() as u32).min(mh));
            let crop = GrayImage::from_u8(x1 - x0, y1 - y0, &wafer.render_map(x0, y0, x1 - x0, y1 - y0))?;
            // The same physical density of corners in the map as in the eye-point.
            let map_cfg = DetectorConfig { cell_px: ((cfg.cell_px as f64) * s).round() as u32, ..cfg.clone() };
            let map_corners = detect_corners(&crop, &map_cfg)?;
            let eye_img = GrayImage::from_u8(eye.width, eye.height, &eye.pixels)?;
            let eye_corners = detect_corners(&eye_img, cfg)?;
            let margin = 8.0;
            let (w, h) = (eye.width as f64, eye.height as f64);
            let mut total = 0;
            let mut errors = Vec::new();
            for c in &map_corners {
                let p = to_eye(t, [c.x as f64 + x0 as f64, c.y as f64 + y0 as f64]);
                if p[0] < margin || p[1] < margin || p[0] > w - 1.0 - margin || p[1] > h - 1.0 - margin {
                    continue;
                }
                total += 1;
                let best = nearest(&eye_corners, p);
                if best <= 1.0 {
                    errors.push(best);
                }
            }
            Ok((total, errors.len(), errors))
        })
        .collect::<Result<_>>()?;
    let map_corners = per_eye.iter().map(|e| e.0).sum();
    let repeated = per_eye.iter().map(|e| e.1).sum();
    let mut errors: Vec<f64> = per_eye.into_iter().flat_map(|e| e.2).collect();
    errors.sort_by(f64::total_cmp);
    let q = |f: f64| if errors.is_empty() { f64::NAN } else { errors[((errors.len() - 1) as f64 * f) as usize] };
    Ok(Row {
        name: name.to_string(),
        eyes: eyes as usize,
        map_corners,
        repeated,
        median_error_px: q(0.5),
        p90_error_px: q(0.9),
    })
}

fn nearest(corners: &[Corner], p: [f64; 2]) -> f64 {
    corners.iter().map(|c| (c.x as f64 - p[0]).hypot(c.y as f64 - p[1])).fold(f64::INFINITY, f64::min)
}

/// Median single-thread time of one 256 × 256 detection, in ms.
fn time_per_eye(cfg: &DetectorConfig) -> Result<f64> {
    let wafer = Wafer::new(SynthConfig { map_size: (2048, 2048), ..SynthConfig::default() });
    let imgs: Vec<GrayImage> = (0..40)
        .map(|i| wafer.eye_point(i))
        .map(|e| GrayImage::from_u8(e.width, e.height, &e.pixels))
        .collect::<Result<_, _>>()?;
    let mut times = Vec::new();
    for _ in 0..3 {
        for img in &imgs {
            let t = Instant::now();
            std::hint::black_box(detect_corners(img, cfg)?);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

/// Runs the table and writes it into `docs/BENCHMARKS.md`.
pub fn run(root: &Path, seed: u64, eyes: u64) -> Result<()> {
    let cfg = DetectorConfig::default();
    let mut settings: Vec<(String, VariationConfig)> = vec![("clean".into(), VariationConfig::clean())];
    for k in VariationKind::ALL {
        settings.push((k.name().into(), VariationConfig::only(k)));
    }
    settings.push(("all combined".into(), VariationConfig::full()));
    let mut rows = Vec::new();
    for (name, v) in settings {
        let row = measure(&name, v, seed, eyes, &cfg)?;
        eprintln!(
            "{:<14} repeatability {:5.1} %  median error {:.3} px",
            row.name,
            100.0 * row.repeated as f64 / row.map_corners.max(1) as f64,
            row.median_error_px
        );
        rows.push(row);
    }
    let ms = time_per_eye(&cfg)?;
    let mut table = String::new();
    table.push_str(&format!(
        "Command: `cargo xtask features --seed {seed} --eyes {eyes}` ({}), 2048 × 2048 map, on-map eye-points 256 × 256.\n\n",
        report::today()
    ));
    table.push_str("| variation | eye-points | map corners in field | re-detected ≤ 1 px | repeatability | median error (px) | p90 error (px) |\n|---|---|---|---|---|---|---|\n");
    for r in &rows {
        table.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} % | {:.3} | {:.3} |\n",
            r.name,
            r.eyes,
            r.map_corners,
            r.repeated,
            100.0 * r.repeated as f64 / r.map_corners.max(1) as f64,
            r.median_error_px,
            r.p90_error_px
        ));
    }
    table.push_str(&format!("\nDetection time, median over 120 calls on one thread, 256 × 256: {ms:.2} ms.\n"));
    println!("{table}");
    report::replace_section(&root.join("docs/BENCHMARKS.md"), "features", &table)?;
    Ok(())
}

/// Writes a picture of the eye-point `index` with its corners (cyan) and the map's corners mapped
/// into it (yellow), for looking at what the detector does.
pub fn picture(out: &Path, seed: u64, index: u64, variation: VariationConfig) -> Result<()> {
    let cfg = DetectorConfig::default();
    let synth =
        SynthConfig { seed, map_size: (2048, 2048), negative_fraction: 0.0, variation, ..SynthConfig::default() };
    let wafer = Wafer::new(synth);
    let eye = wafer.eye_point(index);
    let t = eye.truth.transform.unwrap_or([1.0, 0.0, 0.0, 0.0]);
    let pose = Pose { a: t[0], b: t[1], tx: t[2], ty: t[3] };
    let fp = pose.footprint(eye.width, eye.height).grown(24.0);
    let (x0, y0) = (fp.x0.max(0.0).floor() as u32, fp.y0.max(0.0).floor() as u32);
    let (x1, y1) = ((fp.x1.ceil() as u32).min(2048), (fp.y1.ceil() as u32).min(2048));
    let crop = GrayImage::from_u8(x1 - x0, y1 - y0, &wafer.render_map(x0, y0, x1 - x0, y1 - y0))?;
    let map_cfg = DetectorConfig { cell_px: ((cfg.cell_px as f64) * pose.scale()).round() as u32, ..cfg.clone() };
    let map_corners = detect_corners(&crop, &map_cfg)?;
    let eye_img = GrayImage::from_u8(eye.width, eye.height, &eye.pixels)?;
    let eye_corners = detect_corners(&eye_img, &cfg)?;
    let k = 3u32;
    let big = waferloc_picture::resized(
        &waferloc_picture::grey(eye.width, eye.height, &eye.pixels),
        eye.width * k,
        eye.height * k,
    );
    let mut rgb = waferloc_picture::to_rgb(&big);
    let kf = k as f64;
    for c in &map_corners {
        let p = to_eye(t, [c.x as f64 + x0 as f64, c.y as f64 + y0 as f64]);
        waferloc_picture::cross(
            &mut rgb,
            [(p[0] + 0.5) * kf - 0.5, (p[1] + 0.5) * kf - 0.5],
            4.0,
            waferloc_picture::YELLOW,
        );
    }
    for c in &eye_corners {
        let p = [(c.x as f64 + 0.5) * kf - 0.5, (c.y as f64 + 0.5) * kf - 0.5];
        waferloc_picture::polygon(
            &mut rgb,
            &[[p[0] - 3.0, p[1] - 3.0], [p[0] + 3.0, p[1] - 3.0], [p[0] + 3.0, p[1] + 3.0], [p[0] - 3.0, p[1] + 3.0]],
            waferloc_picture::CYAN,
        );
    }
    eprintln!("{} eye corners, {} map corners", eye_corners.len(), map_corners.len());
    rgb.save(out)?;
    Ok(())
}
