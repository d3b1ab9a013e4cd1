//! `cargo xtask synth`: writes a dataset in the format of BRIEF §4 and a contact sheet.

use std::fs;
use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};
use image::{GrayImage, RgbImage};
use rayon::prelude::*;
use waferloc_synth::{EyePoint, SynthConfig, Wafer};

use crate::progress;
use waferloc_picture as draw;

/// Writes `map.png`, `eyes/NNNNNN.png`, `truth.jsonl`, `meta.json` and, with `sheet`, `contact-sheet.png`.
pub fn write_dataset(out: &Path, config: SynthConfig, eyes: u64, sheet: bool) -> Result<()> {
    fs::create_dir_all(out.join("eyes")).with_context(|| format!("creating {}", out.join("eyes").display()))?;
    let wafer = Wafer::new(config.clone());
    let (mw, mh) = config.map_size;
    eprintln!("rendering the {mw} × {mh} map ...");
    let map = draw::grey(mw, mh, &wafer.render_whole_map());
    map.save(out.join("map.png")).with_context(|| format!("writing {}", out.join("map.png").display()))?;
    let bar = progress::bar(eyes, "eye-points");
    let truths: Vec<String> = (0..eyes)
        .into_par_iter()
        .map(|i| {
            let eye = wafer.eye_point(i);
            let img = draw::grey(eye.width, eye.height, &eye.pixels);
            let path = out.join(&eye.truth.file);
            img.save(&path).with_context(|| format!("writing {}", path.display()))?;
            bar.inc(1);
            Ok(serde_json::to_string(&eye.truth)?)
        })
        .collect::<Result<_>>()?;
    bar.finish_and_clear();
    let mut f = fs::File::create(out.join("truth.jsonl"))?;
    for t in &truths {
        writeln!(f, "{t}")?;
    }
    let meta = serde_json::json!({ "generator": "waferloc-synth", "eyes": eyes, "config": config });
    fs::write(out.join("meta.json"), serde_json::to_string_pretty(&meta)?)?;
    if sheet {
        contact_sheet(&wafer, &map, 12.min(eyes)).save(out.join("contact-sheet.png"))?;
    }
    eprintln!(
        "wrote {eyes} eye-points, truth.jsonl, meta.json{} to {}",
        if sheet { ", contact-sheet.png" } else { "" },
        out.display()
    );
    Ok(())
}

/// The map downscaled with the outlines of the first `n` eye-points, and those eye-points beside it.
pub fn contact_sheet(wafer: &Wafer, map: &GrayImage, n: u64) -> RgbImage {
    let side = 1024u32;
    let k = side as f64 / map.width().max(map.height()) as f64;
    let (sw, sh) = ((map.width() as f64 * k) as u32, (map.height() as f64 * k) as u32);
    let thumb = 240u32;
    let cols = 4u32;
    let rows = (n as u32).div_ceil(cols).max(1);
    let mut sheet = RgbImage::new(sw + 16 + cols * (thumb + 8), sh.max(rows * (thumb + 24) + 24));
    image::imageops::overlay(&mut sheet, &draw::to_rgb(&draw::resized(map, sw, sh)), 0, 0);
    draw::text(
        &mut sheet,
        4,
        4,
        &format!("map {}x{} seed {}", map.width(), map.height(), wafer.config().seed),
        draw::WHITE,
        2,
    );
    let eyes: Vec<EyePoint> = (0..n).map(|i| wafer.eye_point(i)).collect();
    for (i, eye) in eyes.iter().enumerate() {
        let t = &eye.truth;
        let (col, row) = (i as u32 % cols, i as u32 / cols);
        let (x, y) = (sw + 16 + col * (thumb + 8), 24 + row * (thumb + 24));
        let img = draw::grey(eye.width, eye.height, &eye.pixels);
        image::imageops::overlay(&mut sheet, &draw::to_rgb(&draw::resized(&img, thumb, thumb)), x as i64, y as i64);
        let v = &t.variation;
        let label = format!(
            "{} {} {:.0}d x{:.2} g{:.1}{}",
            t.id,
            t.class.name(),
            v.angle_deg,
            v.scale,
            v.gamma,
            if v.inverted { " inv" } else { "" }
        );
        draw::text(&mut sheet, x as i64, y as i64 - 12, &label, if t.present { draw::GREEN } else { draw::RED }, 1);
        if let Some(tr) = t.transform {
            let outline = draw::pose_outline(tr, eye.width, eye.height, k);
            draw::polygon(&mut sheet, &outline, draw::GREEN);
            draw::text(&mut sheet, outline[0][0] as i64, outline[0][1] as i64, &t.id[4..], draw::YELLOW, 1);
        }
    }
    sheet
}
