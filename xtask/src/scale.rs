//! `cargo xtask scale`: how cost grows with the map. Builds maps of 64, 1,000 and 10,000
//! eye-point-sized tiles (256 × 256 px each), streamed from the generator tile by tile (the map's
//! pixels are never whole in memory), and reports for each: build time, index entries, bytes per
//! feature and in total, peak memory, map-file size, save and load time, and on 1,000 eye-points
//! timed one by one on one thread: query time median and p95, hits and false alarms.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde::Serialize;
use waferloc::{GrayImage, Localizer, LocalizerConfig, MapConfig, WaferMap};
use waferloc_picture as draw;
use waferloc_synth::{SynthConfig, Wafer};

use crate::eval::{build_map, quantile, score, Outcome};
use crate::report;

/// One map size's figures.
#[derive(Serialize)]
struct Row {
    tiles: u32,
    map_px: (u32, u32),
    build_s: f64,
    features: usize,
    entries: u64,
    index_bytes: u64,
    bytes_per_feature: f64,
    peak_rss_mib: f64,
    file_bytes: u64,
    save_s: f64,
    load_s: f64,
    query_median_ms: f64,
    query_p95_ms: f64,
    entries_visited_median: f64,
    eyes: usize,
    locatable: usize,
    hits: usize,
    false_alarms: usize,
}

/// Peak resident memory since the last reset, MiB (Linux; 0 elsewhere).
fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Resets the peak so that each map size is measured on its own.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// The tile grids: 8 × 8, 40 × 25 and 100 × 100.
pub const GRIDS: [(u32, u32); 3] = [(8, 8), (40, 25), (100, 100)];

pub fn run(root: &Path, seed: u64, grids: &[(u32, u32)], eyes: u64, keep: bool) -> Result<()> {
    let dir = root.join("target/scale");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut rows = Vec::new();
    for &(gx, gy) in grids {
        let tiles = gx * gy;
        let map_px = (gx * 256, gy * 256);
        reset_peak_rss();
        eprintln!("{tiles} tiles: building the {} × {} map ...", map_px.0, map_px.1);
        let wafer = Wafer::new(SynthConfig { seed, map_size: map_px, ..SynthConfig::default() });
        let (map, build_s) = build_map(&wafer, &MapConfig::default())?;
        let mem = map.index().memory_bytes();
        let (features, entries) = (map.features().len(), map.index().entry_count() as u64);
        let file = dir.join(format!("map-{tiles}.wlm"));
        let t = Instant::now();
        map.save(&file)?;
        let save_s = t.elapsed().as_secs_f64();
        drop(map);
        let file_bytes = std::fs::metadata(&file).map(|m| m.len()).unwrap_or(0);
        let t = Instant::now();
        let map = WaferMap::load(&file)?;
        let load_s = t.elapsed().as_secs_f64();
        let peak = peak_rss_mib();
        if !keep {
            let _ = std::fs::remove_file(&file);
        }
        eprintln!(
            "  built in {build_s:.1} s, saved in {save_s:.1} s, loaded in {load_s:.2} s; timing {eyes} eye-points ..."
        );
        let localizer = Localizer::new(&map, LocalizerConfig::default())?;
        let imgs: Vec<(GrayImage, waferloc_synth::EyeTruth)> = (0..eyes)
            .into_par_iter()
            .map(|i| {
                let e = wafer.eye_point(i);
                GrayImage::from_u8(e.width, e.height, &e.pixels).map(|g| (g, e.truth))
            })
            .collect::<Result<_, _>>()?;
        let (mut ms, mut visited) = (Vec::new(), Vec::new());
        let (mut locatable, mut hits, mut false_alarms) = (0, 0, 0);
        for (img, truth) in &imgs {
            let t = Instant::now();
            let trace = localizer.trace(img, &waferloc::Prior::default())?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            visited.push(trace.stats.entries as f64);
            let answer = trace
                .answers
                .last()
                .cloned()
                .unwrap_or(waferloc::Localization::NotFound(waferloc::NotFoundReason::NoBasis));
            let (outcome, _) = score(truth, &answer, (256, 256));
            locatable += truth.locatable() as usize;
            hits += (outcome == Outcome::Hit && truth.locatable()) as usize;
            false_alarms += (outcome == Outcome::FalseAlarm) as usize;
        }
        let row = Row {
            tiles,
            map_px,
            build_s,
            features,
            entries,
            index_bytes: mem.total() as u64,
            bytes_per_feature: mem.total() as f64 / features.max(1) as f64,
            peak_rss_mib: peak,
            file_bytes,
            save_s,
            load_s,
            query_median_ms: quantile(&mut ms.clone(), 0.5),
            query_p95_ms: quantile(&mut ms, 0.95),
            entries_visited_median: quantile(&mut visited, 0.5),
            eyes: imgs.len(),
            locatable,
            hits,
            false_alarms,
        };
        eprintln!(
            "  query median {:.1} ms, p95 {:.1} ms; hits {}/{}, false alarms {}",
            row.query_median_ms, row.query_p95_ms, hits, locatable, false_alarms
        );
        rows.push(row);
    }
    let body = table(&rows, seed, eyes);
    println!("{body}");
    std::fs::write(dir.join("scale.json"), serde_json::to_string_pretty(&rows)?)?;
    if rows.len() > 1 {
        let img = plot(&rows);
        img.save(root.join("docs/img/scale.png")).context("writing docs/img/scale.png")?;
    }
    report::replace_section(&root.join("docs/BENCHMARKS.md"), "scale", &body)?;
    Ok(())
}

fn table(rows: &[Row], seed: u64, eyes: u64) -> String {
    let mib = |b: f64| b / 1048576.0;
    let mut s = format!(
        "`cargo xtask scale` (seed {seed}, maps of 256 × 256 px tiles streamed from the generator, {eyes} eye-points each \
         timed one by one on one thread, default settings), {}:\n\n\
         | tiles | map px | features | index entries | index MiB | B / feature | peak RSS MiB | build s | file MiB | save s | load s | query median ms | query p95 ms | entries visited (median) | hits / locatable | false alarms |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        report::today()
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} × {} | {} | {} | {:.0} | {:.0} | {:.0} | {:.1} | {:.0} | {:.2} | {:.2} | {:.1} | {:.1} | {:.0} | {} / {} ({:.1} %) | {} |\n",
            r.tiles,
            r.map_px.0,
            r.map_px.1,
            r.features,
            r.entries,
            mib(r.index_bytes as f64),
            r.bytes_per_feature,
            r.peak_rss_mib,
            r.build_s,
            mib(r.file_bytes as f64),
            r.save_s,
            r.load_s,
            r.query_median_ms,
            r.query_p95_ms,
            r.entries_visited_median,
            r.hits,
            r.locatable,
            100.0 * r.hits as f64 / r.locatable.max(1) as f64,
            r.false_alarms
        ));
    }
    if let (Some(a), Some(b)) = (rows.first(), rows.last()) {
        s.push_str(&format!(
            "\nFrom {} to {} tiles ({:.0}× the map): query time × {:.2} (median), index × {:.1}, build × {:.1}, load × {:.1}.\n",
            a.tiles,
            b.tiles,
            b.tiles as f64 / a.tiles as f64,
            b.query_median_ms / a.query_median_ms,
            b.index_bytes as f64 / a.index_bytes as f64,
            b.build_s / a.build_s,
            b.load_s / a.load_s.max(1e-9)
        ));
    }
    s.push_str("\n![cost against map size, log-log](img/scale.png)\n");
    s
}

/// Cost against map size on log-log axes: query median, build time, load time and index size,
/// each relative to its value at the smallest map.
fn plot(rows: &[Row]) -> image::RgbImage {
    let (w, h) = (640u32, 420u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([16, 16, 24]));
    let (x0, x1, y0, y1) = (70.0, 600.0, 360.0, 40.0);
    let lx = |t: f64| (t.log10() - 1.5) / (4.5 - 1.5);
    let (lo, hi) = (-0.5f64, 3.0f64);
    let ly = |r: f64| (r.max(1e-3).log10() - lo) / (hi - lo);
    let px = |t: f64| x0 + lx(t) * (x1 - x0);
    let py = |r: f64| y0 - ly(r) * (y0 - y1);
    draw::polygon(&mut img, &[[x0, y0], [x1, y0], [x1, y1], [x0, y1]], image::Rgb([120, 120, 120]));
    for e in [0i32, 1, 2, 3] {
        let r = 10f64.powi(e);
        draw::text(&mut img, 8, py(r) as i64 - 4, &format!("x{}", r as u64), draw::WHITE, 1);
    }
    for t in [100.0, 1000.0, 10000.0] {
        draw::text(&mut img, px(t) as i64 - 16, (y0 + 10.0) as i64, &format!("{}", t as u64), draw::WHITE, 1);
    }
    type Series = (&'static str, draw::Colour, fn(&Row) -> f64);
    let series: [Series; 4] = [
        ("query median", draw::GREEN, |r| r.query_median_ms),
        ("build time", draw::YELLOW, |r| r.build_s),
        ("load time", draw::CYAN, |r| r.load_s),
        ("index bytes", draw::RED, |r| r.index_bytes as f64),
    ];
    let base = &rows[0];
    for (k, (name, colour, f)) in series.iter().enumerate() {
        let pts: Vec<[f64; 2]> = rows.iter().map(|r| [px(r.tiles as f64), py(f(r) / f(base).max(1e-12))]).collect();
        for pair in pts.windows(2) {
            draw::polygon(&mut img, pair, *colour);
        }
        for p in &pts {
            draw::cross(&mut img, *p, 3.0, *colour);
        }
        draw::text(&mut img, 90, 50 + 14 * k as i64, name, *colour, 1);
    }
    // The map's own growth, for reference.
    let map_line = [[px(base.tiles as f64), py(1.0)], [px(10000.0), py(10000.0 / base.tiles as f64)]];
    draw::polygon(&mut img, &map_line, image::Rgb([90, 90, 90]));
    draw::text(&mut img, 90, 50 + 14 * 4, "map size (proportional)", image::Rgb([150, 150, 150]), 1);
    draw::text(&mut img, 200, 395, "tiles of 256 x 256 px (cost relative to the smallest map)", draw::WHITE, 1);
    img
}
