//! `locate --overlay DIR`: a picture of each answer, the map region with the eye-point's outline
//! at the found pose (or at the candidates) and the matched features, beside the eye-point.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use waferloc::{GrayImage, Localization, MapPixels, MapSource, NotFoundReason, WaferMap};
use waferloc_picture::{grey_stretched, overlay, Overlay, PoseMark, GREEN, RED, YELLOW};

/// A matched feature pair, `(eye px, map px)`.
type Match = ([f64; 2], [f64; 2]);

/// Side of each half of a picture, px.
const SIDE: u32 = 480;
/// The map region shown is at most this wide and high, map px.
const MAX_REGION_PX: f64 = 4096.0;

/// Writes the pictures of a batch.
pub struct Pictures {
    dir: PathBuf,
    pixels: MapPixels,
    map_size: (u32, u32),
    names: HashSet<String>,
}

impl Pictures {
    /// Pictures into `dir` (created if need be), reading the map's pixels from `source`.
    pub fn new(dir: PathBuf, source: Option<MapSource>, map: &WaferMap) -> Result<Self> {
        let Some(source) = source else {
            bail!("--overlay needs the map's pixels: the map file names no source image; pass --map-image MAP.png");
        };
        if let MapSource::Image { path } = &source {
            if !path.exists() {
                bail!("--overlay: the map image {} does not exist; pass --map-image MAP.png", path.display());
            }
        }
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        Ok(Self { dir, pixels: MapPixels::new(source), map_size: (map.width(), map.height()), names: HashSet::new() })
    }

    /// Draws the picture of `answer` for the eye-point `eye` read from `file`; returns its path.
    pub fn draw(&mut self, file: &Path, eye: &GrayImage, answer: &Localization) -> Result<PathBuf> {
        let stem = file.file_stem().map_or("eye".into(), |s| s.to_string_lossy().into_owned());
        let mut name = format!("{stem}.png");
        let mut k = 1;
        while !self.names.insert(name.clone()) {
            k += 1;
            name = format!("{stem}-{k}.png");
        }
        let (poses, matches, caption): (Vec<PoseMark>, &[Match], String) = match answer {
            Localization::Found(f) => (
                vec![PoseMark { transform: f.transform, colour: GREEN, label: "found".into() }],
                &f.matches,
                format!(
                    "found at ({:.2}, {:.2}) px, {:.2} deg, scale {:.4}, {} inliers, rms {:.3} px",
                    f.center[0], f.center[1], f.angle_deg, f.scale, f.inliers, f.rms_px
                ),
            ),
            Localization::Ambiguous { candidates } => (
                candidates
                    .iter()
                    .take(6)
                    .enumerate()
                    .map(|(i, t)| PoseMark { transform: *t, colour: YELLOW, label: format!("candidate {}", i + 1) })
                    .collect(),
                &[],
                format!("ambiguous: {} candidates explain it about equally well", candidates.len()),
            ),
            Localization::NotFound(reason) => match reason {
                NotFoundReason::NotVerified { best_transform: Some(t), best_inliers, best_false_alarm_log10 } => (
                    vec![PoseMark { transform: *t, colour: RED, label: "best, rejected".into() }],
                    &[],
                    format!(
                        "not found: best candidate {best_inliers} inliers, 10^{best_false_alarm_log10:.1} false alarms expected"
                    ),
                ),
                NotFoundReason::EdgesDisagree { transform, corner_rms_px, refined_rms_px } => (
                    vec![PoseMark { transform: *transform, colour: RED, label: "corners' pose, rejected".into() }],
                    &[],
                    format!(
                        "not found: corners and edges disagree (corner matches {corner_rms_px:.2} px RMS, {refined_rms_px:.2} px refined on the edges)"
                    ),
                ),
                other => (Vec::new(), &[], format!("not found: {}", serde_json::to_string(other).unwrap_or_default())),
            },
        };
        let eye_grey = grey_stretched(eye.width(), eye.height(), eye.pixels());
        let (origin, map_grey) = self.region_around(&poses, eye)?;
        let picture = overlay(
            &Overlay {
                map: &map_grey,
                map_origin: origin,
                eye: &eye_grey,
                poses,
                matches,
                caption: vec![file.display().to_string(), caption],
            },
            SIDE,
        );
        let path = self.dir.join(name);
        picture.save(&path).with_context(|| format!("cannot write {}", path.display()))?;
        Ok(path)
    }

    /// The map's pixels around the poses' footprints (a margin of a quarter field), or a blank
    /// square when there is no pose to show.
    fn region_around(&mut self, poses: &[PoseMark], eye: &GrayImage) -> Result<([f64; 2], image::GrayImage)> {
        let (w, h) = (eye.width() as f64, eye.height() as f64);
        let mut bounds: Option<[f64; 4]> = None;
        for p in poses {
            let [a, b, tx, ty] = p.transform;
            for [x, y] in [[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]] {
                let q = [a * x - b * y + tx, b * x + a * y + ty];
                let r = bounds.get_or_insert([q[0], q[1], q[0], q[1]]);
                *r = [r[0].min(q[0]), r[1].min(q[1]), r[2].max(q[0]), r[3].max(q[1])];
            }
            // Far-apart candidates: show the region of the first ones only.
            if let Some(r) = bounds {
                if r[2] - r[0] > MAX_REGION_PX || r[3] - r[1] > MAX_REGION_PX {
                    break;
                }
            }
        }
        let Some([x0, y0, x1, y1]) = bounds else {
            return Ok(([0.0, 0.0], image::GrayImage::new(eye.width(), eye.height())));
        };
        let m = 0.25 * w.max(h);
        let x0 = (x0 - m).max(0.0).floor();
        let y0 = (y0 - m).max(0.0).floor();
        let x1 = (x1 + m).min(self.map_size.0 as f64).ceil().min(x0 + MAX_REGION_PX);
        let y1 = (y1 + m).min(self.map_size.1 as f64).ceil().min(y0 + MAX_REGION_PX);
        let (cw, ch) = ((x1 - x0).max(1.0) as u32, (y1 - y0).max(1.0) as u32);
        let crop = self.pixels.crop(x0 as i64, y0 as i64, cw, ch).context("cannot read the map's pixels")?;
        Ok(([x0, y0], grey_stretched(cw, ch, crop.pixels())))
    }
}
