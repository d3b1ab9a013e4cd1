//! `cargo xtask eval --self-similar N`: which locatable eye-points the map itself repeats, so that
//! no method could tell where they are, which hold too few corners to be found from corners, and
//! how waferloc answers each kind.
//!
//! The benchmark calls an eye-point locatable when it lies on the map and mostly sees neither
//! blank nor array content (`EyeTruth::locatable`). That says nothing of the view as a whole: a
//! row of bond pads, or logic beside an array, may look the same one pitch away. This study asks
//! the map, without variation. For each locatable eye-point it cuts two axis-aligned boxes of the
//! clean map around the true centre: the largest inside the view's footprint and the smallest
//! holding it. It correlates each with the map around it (zero-mean NCC over every translation
//! within [`SEARCH_PX`], by [`NgcMatcher`]) and keeps the best score of a local maximum more than
//! [`HIT_PX`] away from the box's own place. When even the box *holding* the view has an exact
//! translated copy (a score of 1), the view has one too: it is repeated, and the only right
//! answers are "ambiguous" or "not found". When the box *inside* the view has none, the view is
//! unique under translation, and a perfect method finds it. The views between are undetermined.
//! Below 1 the scores are not monotone in the box: a large box can dilute the one feature that
//! tells a copy apart. Copies farther than [`SEARCH_PX`], or turned by a quarter turn, are not
//! looked for.
//!
//! It also counts the map's corners inside each view's footprint: a view that holds fewer than a
//! pose's least inliers cannot be found from corners at all, however well they are detected.

use std::fs;
use std::path::Path;

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde::Serialize;
use waferloc::{GrayImage, Localizer, LocalizerConfig, MapConfig};
use waferloc_synth::{SynthConfig, VariationConfig, Wafer};

use crate::eval::{
    answer_kind, answers_header, answers_row, build_map, map_corners_in_view, map_corners_table, score, truth_centre,
    Answered,
};
use crate::ngc::NgcMatcher;
use crate::progress;

/// How far from the true place a copy is looked for, px (map).
pub const SEARCH_PX: usize = 256;
/// A copy must lie farther than this from the box's own place, px: the hit criterion's distance.
pub const HIT_PX: f64 = 2.0;
/// Scores at and above which a copy counts, in the table's columns.
const THRESHOLDS: [f32; 4] = [0.999, 0.99, 0.95, 0.9];

/// One locatable eye-point: what waferloc answered and how well the map repeats its view.
#[derive(Serialize)]
struct Row {
    id: u64,
    #[serde(flatten)]
    answered: Answered,
    /// Best score of a copy of the box inside the view (1 when the box is flat: [`best_copy`]).
    inner_copy: f32,
    /// Best score of a copy of the box holding the view.
    outer_copy: f32,
}

/// The best zero-mean NCC of a translated copy of the map's box `[x0, y0, x1, y1)` (map px) within
/// [`SEARCH_PX`] of it, more than [`HIT_PX`] away; 1 when the box is flat (it matches any flat
/// place), 0 when nothing scores above 0.
fn best_copy(map: &[f32], (mw, mh): (usize, usize), [x0, y0, x1, y1]: [usize; 4]) -> Result<f32> {
    let (bw, bh) = (x1 - x0, y1 - y0);
    let (cx0, cy0) = (x0.saturating_sub(SEARCH_PX), y0.saturating_sub(SEARCH_PX));
    let (cx1, cy1) = ((x1 + SEARCH_PX).min(mw), (y1 + SEARCH_PX).min(mh));
    let (cw, ch) = (cx1 - cx0, cy1 - cy0);
    let crop: Vec<f32> = (cy0..cy1).flat_map(|y| map[y * mw + cx0..y * mw + cx1].iter().copied()).collect();
    let template: Vec<f32> = (y0..y1).flat_map(|y| map[y * mw + x0..y * mw + x1].iter().copied()).collect();
    let matcher = NgcMatcher::new(&crop, cw, ch, (bw, bh))?;
    let Some(ncc) = matcher.surface(&template) else { return Ok(1.0) };
    let (vw, vh) = matcher.translations();
    let own = ((x0 - cx0) as f64, (y0 - cy0) as f64);
    let at = |u: usize, v: usize| ncc[v * vw + u];
    let mut best = 0f32;
    for v in 0..vh {
        for u in 0..vw {
            let c = at(u, v);
            if c <= best || (u as f64 - own.0).hypot(v as f64 - own.1) <= HIT_PX {
                continue;
            }
            let peak = (v.saturating_sub(1)..(v + 2).min(vh))
                .all(|y| (u.saturating_sub(1)..(u + 2).min(vw)).all(|x| at(x, y) <= c));
            if peak {
                best = c;
            }
        }
    }
    Ok(best)
}

/// The box of whole pixels from `lo` to `hi` on each axis, clamped to the map.
fn pixel_box(lo: [f64; 2], hi: [f64; 2], (mw, mh): (usize, usize)) -> [usize; 4] {
    let clamp = |v: f64, n: usize| (v.max(0.0) as usize).min(n);
    [clamp(lo[0], mw), clamp(lo[1], mh), clamp(hi[0], mw), clamp(hi[1], mh)]
}

/// Runs the study on the locatable eye-points among the first `n` of `seed`; prints the table and
/// writes `target/eval/self-similarity.md` and `.jsonl`.
pub fn run(root: &Path, seed: u64, map_size: (u32, u32), n: u64, variation: VariationConfig) -> Result<()> {
    let wafer = Wafer::new(SynthConfig { seed, map_size, variation, ..SynthConfig::default() });
    eprintln!("building the {} × {} map of seed {seed} ...", map_size.0, map_size.1);
    let (map, _) = build_map(&wafer, &MapConfig::default())?;
    let localizer = Localizer::new(&map, LocalizerConfig::default())?;
    let size = wafer.config().eye_size;
    let grey: Vec<f32> = wafer.render_whole_map().iter().map(|&p| p as f32 / 255.0).collect();
    let dims = (map_size.0 as usize, map_size.1 as usize);
    let bar = progress::bar(n, "self-similar");
    let mut rows: Vec<Row> = (0..n)
        .into_par_iter()
        .filter_map(|i| {
            let eye = wafer.eye_point(i);
            bar.inc(1);
            let (t, c) = (eye.truth.transform?, truth_centre(&eye.truth, size)?);
            eye.truth.locatable().then_some((i, eye, t, c))
        })
        .map(|(i, eye, t, c)| -> Result<Row> {
            let img = GrayImage::from_u8(eye.width, eye.height, &eye.pixels)?;
            let answer = localizer.localize(&img)?;
            let answer = answer_kind(score(&eye.truth, &answer, size).0, &answer);
            // The footprint is a square of side `field · scale` turned by the truth's angle: the
            // axis-aligned square inside it has side `field · scale / k`, the one holding it
            // `field · scale · k`, with k = |cos| + |sin|; a pixel to spare each way.
            let (scale, k) = (t[0].hypot(t[1]), (t[0].abs() + t[1].abs()) / t[0].hypot(t[1]));
            let side = size.0.min(size.1) as f64 * scale;
            let half_in = side / k / 2.0 - 1.0;
            let half_out = side * k / 2.0 + 1.0;
            let inner = pixel_box([c[0] - half_in, c[1] - half_in], [c[0] + half_in, c[1] + half_in], dims);
            let outer = pixel_box([c[0] - half_out, c[1] - half_out], [c[0] + half_out, c[1] + half_out], dims);
            let map_corners = map_corners_in_view(&map, &eye.truth, size).unwrap_or(0);
            Ok(Row {
                id: i,
                answered: Answered { map_corners, answer, class: eye.truth.class },
                inner_copy: best_copy(&grey, dims, inner).with_context(|| format!("eye-point {i}, inner box"))?,
                outer_copy: best_copy(&grey, dims, outer).with_context(|| format!("eye-point {i}, outer box"))?,
            })
        })
        .collect::<Result<_>>()?;
    bar.finish_and_clear();
    rows.sort_by_key(|r| r.id);
    let body = table(seed, n, &rows);
    println!("{body}");
    let dir = root.join("target/eval");
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    fs::write(dir.join("self-similarity.md"), &body).context("writing self-similarity.md")?;
    let jsonl: String = rows.iter().filter_map(|r| serde_json::to_string(r).ok()).map(|l| l + "\n").collect();
    fs::write(dir.join("self-similarity.jsonl"), jsonl).context("writing self-similarity.jsonl")?;
    Ok(())
}

/// The report: answers by how well the map repeats the view, at each threshold, and by the map's
/// corners in the view.
fn table(seed: u64, n: u64, rows: &[Row]) -> String {
    let select = |keep: &dyn Fn(&Row) -> bool| rows.iter().filter(|r| keep(r)).map(|r| &r.answered).collect::<Vec<_>>();
    let mut s = format!(
        "`cargo xtask eval --self-similar {n} --seed {seed}`: the {} locatable eye-points among the first {n}, split by \
         the best zero-mean NCC of a translated copy, more than {HIT_PX} px away and within {SEARCH_PX} px, of the \
         clean map's axis-aligned box inside the view's footprint (\"inner\") or holding it (\"outer\").\n\n{}",
        rows.len(),
        answers_header("views")
    );
    s.push_str(&answers_row("all locatable", &select(&|_| true)));
    for t in THRESHOLDS {
        s.push_str(&answers_row(&format!("repeated: outer copy ≥ {t}"), &select(&|r| r.outer_copy >= t)));
    }
    for t in THRESHOLDS {
        s.push_str(&answers_row(&format!("unique: no inner copy ≥ {t}"), &select(&|r| r.inner_copy < t)));
    }
    s.push_str(&format!(
        "\nThe same eye-points by the map's corners inside the view's footprint (a pose needs {} inliers to verify):\n\n",
        LocalizerConfig::default().verify.min_inliers
    ));
    s.push_str(&map_corners_table(&select(&|_| true)));
    s
}
#[cfg(test)]
mod tests {
    use super::*;

    use crate::ngc::tests::texture;

    #[test]
    fn a_box_of_a_periodic_map_has_a_copy_one_period_away_and_one_of_noise_has_none() {
        let (w, h) = (160, 120);
        // Noise repeated every 23 px along x: a box 40 px wide has exact copies 23 px away.
        let tile = texture(23, h);
        let periodic: Vec<f32> = (0..w * h).map(|k| tile[(k / w) * 23 + (k % w) % 23]).collect();
        let copy = best_copy(&periodic, (w, h), [60, 40, 100, 80]).expect("fits");
        assert!(copy > 0.999, "periodic map: best copy {copy}");
        let copy = best_copy(&texture(w, h), (w, h), [60, 40, 100, 80]).expect("fits");
        assert!(copy < 0.5, "noise: best copy {copy}");
    }

    #[test]
    fn a_flat_box_matches_any_flat_place() {
        let mut map = texture(100, 100);
        for y in 20..60 {
            for x in 20..60 {
                map[y * 100 + x] = 0.25;
            }
        }
        assert_eq!(best_copy(&map, (100, 100), [30, 30, 50, 50]).expect("fits"), 1.0);
    }

    #[test]
    fn boxes_are_clamped_to_the_map() {
        assert_eq!(pixel_box([-3.2, 10.5], [40.7, 130.0], (100, 120)), [0, 10, 40, 120]);
    }
}
