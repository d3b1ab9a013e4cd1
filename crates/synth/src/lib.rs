//! Synthetic bright-field wafers and eye-points with exact truth — the ground on which every
//! waferloc figure is measured.
//!
//! A [`Wafer`] is a seeded layout (a reticle field of differing dies with scribe lanes, each die
//! partitioned into logic, routing, pad, mark, array and blank regions; see [`layout`]) and the
//! optics that image it. Any rectangle of the map renders deterministically from
//! `(seed, rectangle)` ([`Wafer::render_map`]), so maps of any size are produced tile by tile.
//! Eye-points are new images of the same wafer rendered from the geometry at their pose, with
//! their own illumination and noise, then process and image variation ([`variation`] documents
//! the fixed order of the steps). Negatives come from a second layout that is never indexed.
//!
//! Invariants:
//! - Every random draw comes from `rand_chacha` streams derived from the dataset seed by
//!   [`seed::sub_seed`]: eye-point `i` is the same whatever else is generated, in any order, on any
//!   machine.
//! - An eye-point's `transform` maps its pixels to map pixels exactly (BRIEF §3): the renderer
//!   evaluates the layout at the transformed pixel centres. An on-map eye-point lies wholly inside
//!   the map.
//! - This crate neither reads nor writes files; `xtask` does.
//!
//! ```
//! use waferloc_synth::{SynthConfig, Wafer};
//! let wafer = Wafer::new(SynthConfig { map_size: (512, 512), ..SynthConfig::default() });
//! let tile = wafer.render_map(0, 0, 64, 64);
//! assert_eq!(tile.len(), 64 * 64);
//! let eye = wafer.eye_point(0);
//! assert_eq!(eye.pixels.len(), 256 * 256);
//! ```

pub mod layout;
pub mod render;
pub mod seed;
pub mod variation;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use layout::{BBox, ClassShares, ContentClass, Layout, LayoutConfig, Rect};
pub use render::{GeometryChange, Optics, Pose};
pub use variation::{AppliedVariation, VariationConfig, VariationKind};

use seed::{hash_unit, sub_seed};

/// Everything that defines a synthetic dataset. Defaults are the standard benchmark's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    /// The dataset seed. Default 1.
    pub seed: u64,
    /// Map size in px. Default 4096 × 4096.
    pub map_size: (u32, u32),
    /// Eye-point size in px. Default 256 × 256.
    pub eye_size: (u32, u32),
    /// Fraction of eye-points taken from a layout that is not on the map. Default 0.1.
    pub negative_fraction: f64,
    /// The reticle layout.
    pub layout: LayoutConfig,
    /// The microscope.
    pub optics: Optics,
    /// Variation applied to eye-points.
    pub variation: VariationConfig,
    /// Sensor noise σ of the map, full scale. Default 0.004.
    pub map_noise_sigma: f64,
    /// Amplitude of the map's slow illumination drift. Default 0.03.
    pub map_illumination: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            map_size: (4096, 4096),
            eye_size: (256, 256),
            negative_fraction: 0.1,
            layout: LayoutConfig::default(),
            optics: Optics::default(),
            variation: VariationConfig::full(),
            map_noise_sigma: 0.004,
            map_illumination: 0.03,
        }
    }
}

/// The truth about one eye-point (one line of `truth.jsonl`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EyeTruth {
    /// Six-digit id.
    pub id: String,
    /// Path in a dataset, `eyes/<id>.png`.
    pub file: String,
    /// True when the eye-point is on the map.
    pub present: bool,
    /// Eye-point px → map px, `[a, b, tx, ty]`, when present.
    pub transform: Option<[f64; 4]>,
    /// What the eye-point mostly sees.
    pub class: ContentClass,
    /// Fraction of the field over blank or periodic content.
    pub unlocatable_fraction: f64,
    /// What was applied.
    pub variation: AppliedVariation,
}

impl EyeTruth {
    /// True when the eye-point can in principle be located: on the map, and not over blank or
    /// purely periodic content (BRIEF §1).
    pub fn locatable(&self) -> bool {
        self.present && !matches!(self.class, ContentClass::Blank | ContentClass::Array)
    }
}

/// A rendered eye-point: 8-bit grey pixels, row major, with its truth.
#[derive(Clone, Debug)]
pub struct EyePoint {
    /// Width in px.
    pub width: u32,
    /// Height in px.
    pub height: u32,
    /// Row-major grey levels.
    pub pixels: Vec<u8>,
    /// The truth.
    pub truth: EyeTruth,
}

/// A synthetic wafer: the map's layout, the never-indexed layout negatives come from, and optics.
#[derive(Clone, Debug)]
pub struct Wafer {
    config: SynthConfig,
    layout: Layout,
    elsewhere: Layout,
}

impl Wafer {
    /// The wafer of `config.seed`.
    pub fn new(config: SynthConfig) -> Self {
        let layout = Layout::new(config.seed, config.layout.clone());
        let elsewhere = Layout::new(sub_seed(config.seed, &[0x0ff_3a9]), config.layout.clone());
        Self { config, layout, elsewhere }
    }

    /// The configuration.
    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// The map's layout.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Renders the map rectangle with top-left pixel `(x0, y0)` and size `w × h` as 8-bit grey.
    /// Tiles agree exactly with the same pixels of any other tiling.
    pub fn render_map(&self, x0: u32, y0: u32, w: u32, h: u32) -> Vec<u8> {
        let pose = Pose::translation(x0 as f64, y0 as f64);
        let rects = self.layout.rects_in(&pose.footprint(w, h).grown(8.0));
        let img =
            render::render(&rects, &pose, (w, h), &self.config.optics, &GeometryChange::default(), self.config.seed);
        let (mw, mh) = (self.config.map_size.0 as f64, self.config.map_size.1 as f64);
        let noise_seed = sub_seed(self.config.seed, &[21]);
        let amp = self.config.map_illumination;
        let mut out = Vec::with_capacity(img.len());
        for (k, v) in img.into_iter().enumerate() {
            let (x, y) = (x0 as u64 + (k as u64 % w as u64), y0 as u64 + (k as u64 / w as u64));
            let (nx, ny) = (x as f64 / mw, y as f64 / mh);
            let gain = 1.0 + amp * ((nx * 5.1 + 0.3).sin() * (ny * 4.3 + 1.1).cos());
            // Box–Muller from two per-pixel hashes: the same noise whatever the tiling.
            let (u1, u2) = (hash_unit(noise_seed, x, y).max(1e-12), hash_unit(noise_seed ^ 1, x, y));
            let n = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            let g = v as f64 * gain + n * self.config.map_noise_sigma;
            out.push((g.clamp(0.0, 1.0) * 255.0).round() as u8);
        }
        out
    }

    /// Renders the whole map (fine up to a few thousand px a side; larger maps go tile by tile).
    pub fn render_whole_map(&self) -> Vec<u8> {
        let (w, h) = self.config.map_size;
        self.render_map(0, 0, w, h)
    }

    /// The truth and pose of eye-point `index`, without rendering it.
    pub fn eye_truth(&self, index: u64) -> EyeTruth {
        self.draw_eye(index, None).0
    }

    /// The truth and pose of eye-point `index`; with `at`, on the map at that pose instead of
    /// the drawn one (the image variation stays eye-point `index`'s).
    fn draw_eye(&self, index: u64, at: Option<&Pose>) -> (EyeTruth, Pose) {
        let cfg = &self.config;
        let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(cfg.seed, &[100, index]));
        let present = rng.random::<f64>() >= cfg.negative_fraction || at.is_some();
        let mut variation = variation::draw_geometry(&cfg.variation, &mut rng, cfg.optics.substrate);
        let (ew, eh) = cfg.eye_size;
        let (mw, mh) = (cfg.map_size.0 as f64, cfg.map_size.1 as f64);
        // The footprint's half-diagonal bounds its reach at any angle: keep it inside the map.
        let reach = variation.scale * (((ew as f64) / 2.0).hypot((eh as f64) / 2.0)) + 2.0;
        let cx = rng.random_range(reach..(mw - 1.0 - reach).max(reach + 1.0));
        let cy = rng.random_range(reach..(mh - 1.0 - reach).max(reach + 1.0));
        if !cfg.variation.has(VariationKind::Rotation) && !cfg.variation.has(VariationKind::Scale) {
            variation.angle_deg = 0.0;
        }
        let pose = match at {
            Some(pose) => {
                variation.angle_deg = pose.b.atan2(pose.a).to_degrees().rem_euclid(360.0);
                variation.scale = pose.scale();
                *pose
            }
            None => Pose::centred([cx, cy], variation.angle_deg, variation.scale, ew, eh),
        };
        let layout = if present { &self.layout } else { &self.elsewhere };
        let (class, unlocatable_fraction) = classify(layout, &pose, cfg.eye_size);
        let id = format!("{index:06}");
        let truth = EyeTruth {
            file: format!("eyes/{id}.png"),
            id,
            present,
            transform: present.then(|| pose.to_array()),
            class,
            unlocatable_fraction,
            variation,
        };
        (truth, pose)
    }

    /// Renders eye-point `index` with its variation.
    pub fn eye_point(&self, index: u64) -> EyePoint {
        self.render_eye(index, None)
    }

    /// Eye-point `index`'s process and image variation, seen on the map at `pose` (eye px → map
    /// px): the stage-path scans of `cargo xtask eval --track`, where the pose follows the scan.
    /// The pose's footprint should lie inside the map; what falls outside renders as substrate.
    pub fn eye_point_at(&self, index: u64, pose: &Pose) -> EyePoint {
        self.render_eye(index, Some(pose))
    }

    fn render_eye(&self, index: u64, at: Option<&Pose>) -> EyePoint {
        let (mut truth, pose) = self.draw_eye(index, at);
        let cfg = &self.config;
        let layout = if truth.present { &self.layout } else { &self.elsewhere };
        let rects = layout.rects_in(&pose.footprint(cfg.eye_size.0, cfg.eye_size.1).grown(8.0));
        let mut img = render::render(&rects, &pose, cfg.eye_size, &cfg.optics, &truth.variation.process, layout.seed());
        let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(cfg.seed, &[101, index]));
        let pixels =
            variation::apply_image_variation(&cfg.variation, &mut truth.variation, &mut img, cfg.eye_size, &mut rng);
        EyePoint { width: cfg.eye_size.0, height: cfg.eye_size.1, pixels, truth }
    }
}

impl Wafer {
    /// A clean view of the map (no process or image variation) through the eye-point camera at
    /// `pose` (eye px → map px), with its truth: for property tests of localization at any pose.
    pub fn view_at(&self, pose: &Pose) -> EyePoint {
        let cfg = &self.config;
        let (w, h) = cfg.eye_size;
        let rects = self.layout.rects_in(&pose.footprint(w, h).grown(8.0));
        let mut img = render::render(&rects, pose, (w, h), &cfg.optics, &GeometryChange::default(), self.layout.seed());
        let mut variation = AppliedVariation {
            angle_deg: pose.b.atan2(pose.a).to_degrees(),
            scale: pose.scale(),
            gamma: 1.0,
            ..Default::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(cfg.seed, &[102]));
        let clean = VariationConfig::clean();
        let pixels = variation::apply_image_variation(&clean, &mut variation, &mut img, (w, h), &mut rng);
        let (class, unlocatable_fraction) = classify(&self.layout, pose, (w, h));
        let truth = EyeTruth {
            id: "view".into(),
            file: String::new(),
            present: true,
            transform: Some(pose.to_array()),
            class,
            unlocatable_fraction,
            variation,
        };
        EyePoint { width: w, height: h, pixels, truth }
    }
}

/// The class an eye-point mostly sees, from a 16 × 16 grid of samples over its field: blank when
/// ≥ 90 % of it is blank or scribe lane, array when ≥ 90 % is array or blank (purely periodic),
/// otherwise the most frequent locatable class.
fn classify(layout: &Layout, pose: &Pose, (w, h): (u32, u32)) -> (ContentClass, f64) {
    let mut counts = [0usize; ContentClass::ALL.len()];
    let n = 16;
    for j in 0..n {
        for i in 0..n {
            let x = (i as f64 + 0.5) / n as f64 * w as f64 - 0.5;
            let y = (j as f64 + 0.5) / n as f64 * h as f64 - 0.5;
            let [gx, gy] = pose.apply(x, y);
            let c = layout.class_at(gx, gy);
            counts[ContentClass::ALL.iter().position(|&k| k == c).unwrap_or(0)] += 1;
        }
    }
    let total = (n * n) as f64;
    let frac = |c: ContentClass| counts[ContentClass::ALL.iter().position(|&k| k == c).unwrap_or(0)] as f64 / total;
    let blank = frac(ContentClass::Blank) + frac(ContentClass::Scribe);
    let array = frac(ContentClass::Array);
    if blank >= 0.9 {
        return (ContentClass::Blank, blank + array);
    }
    if array > 0.0 && array + blank >= 0.9 {
        return (ContentClass::Array, blank + array);
    }
    let best = [ContentClass::Logic, ContentClass::Routing, ContentClass::Pads, ContentClass::Marks]
        .into_iter()
        .max_by(|a, b| frac(*a).total_cmp(&frac(*b)))
        .unwrap_or(ContentClass::Logic);
    (best, blank + array)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> SynthConfig {
        SynthConfig { map_size: (1024, 1024), ..SynthConfig::default() }
    }

    #[test]
    fn tiles_agree_with_the_whole_map() {
        let w = Wafer::new(small());
        let whole = w.render_map(0, 0, 300, 200);
        let tile = w.render_map(100, 50, 120, 90);
        for y in 0..90 {
            for x in 0..120 {
                assert_eq!(tile[y * 120 + x], whole[(y + 50) * 300 + x + 100]);
            }
        }
    }

    #[test]
    fn same_seed_same_eye_point() {
        let a = Wafer::new(small()).eye_point(5);
        let b = Wafer::new(small()).eye_point(5);
        assert_eq!(a.pixels, b.pixels);
        assert_eq!(a.truth, b.truth);
        let c = Wafer::new(SynthConfig { seed: 2, ..small() }).eye_point(5);
        assert_ne!(a.pixels, c.pixels);
    }

    #[test]
    fn on_map_eye_points_lie_inside_the_map() {
        let w = Wafer::new(small());
        for i in 0..200 {
            let t = w.eye_truth(i);
            if let Some(tr) = t.transform {
                let pose = Pose { a: tr[0], b: tr[1], tx: tr[2], ty: tr[3] };
                let fp = pose.footprint(256, 256);
                assert!(fp.x0 >= -0.5 && fp.y0 >= -0.5 && fp.x1 <= 1023.5 && fp.y1 <= 1023.5, "{fp:?}");
            }
        }
    }

    #[test]
    fn an_eye_point_at_its_own_pose_is_that_eye_point() {
        let w = Wafer::new(small());
        // Eye-point 3's own pose and variation: placing it there reproduces it exactly.
        let own = (0..20).map(|i| w.eye_point(i)).find(|e| e.truth.present).expect("an on-map eye-point");
        let index: u64 = own.truth.id.parse().expect("numeric id");
        let tr = own.truth.transform.expect("on the map");
        let pose = Pose { a: tr[0], b: tr[1], tx: tr[2], ty: tr[3] };
        let again = w.eye_point_at(index, &pose);
        assert_eq!(again.pixels, own.pixels);
        assert_eq!(again.truth, own.truth);
        // Elsewhere: on the map at the pose given, whatever the stream drew.
        let moved = Pose::centred([500.0, 400.0], 30.0, 1.1, 256, 256);
        let e = w.eye_point_at(index, &moved);
        assert!(e.truth.present);
        assert_eq!(e.truth.transform, Some(moved.to_array()));
        assert!((e.truth.variation.angle_deg - 30.0).abs() < 1e-9 && (e.truth.variation.scale - 1.1).abs() < 1e-9);
        assert_ne!(e.pixels, own.pixels);
    }
}
