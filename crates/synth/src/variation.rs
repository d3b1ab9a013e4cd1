//! Process and image variation: what makes an eye-point look unlike the map.
//!
//! The steps run in a fixed order (the order of [`VariationKind::ALL`] after the pose):
//! 1. pose (rotation, scale, sub-pixel position);
//! 2. geometric process variation on the layout (line-width bias, corner rounding, layer
//!    misregistration, a layer's contrast changed or gone), then analytic rendering;
//! 3. the eye-point's own illumination non-uniformity (always on);
//! 4. obliteration (blobs, rectangles, scratches) — particles sit on the wafer;
//! 5. gamma; 6. contrast inversion; 7. defocus blur; 8. Gaussian noise; 9. 8-bit quantisation.

use image::{ImageBuffer, Luma};
use imageproc::drawing::{draw_filled_ellipse_mut, draw_filled_rect_mut, draw_polygon_mut};
use imageproc::point::Point;
use imageproc::rect::Rect as DrawRect;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::layout::LAYERS;
use crate::render::GeometryChange;

/// One kind of variation, each of which can be switched on alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VariationKind {
    /// Any angle, 0–360°.
    Rotation,
    /// Scale 0.8–1.25 (log-uniform).
    Scale,
    /// Line-width bias, corner rounding, misregistration, layer contrast.
    Process,
    /// Blobs, rectangles and scratches over up to 25 % of the field.
    Obliteration,
    /// Gamma 0.5–2 (log-uniform).
    Gamma,
    /// Contrast inversion, probability 0.3.
    Inversion,
    /// Gaussian blur σ 0–1.5 px.
    Blur,
    /// Gaussian noise.
    Noise,
}

impl VariationKind {
    /// Every kind, in the order the steps are applied.
    pub const ALL: [VariationKind; 8] = [
        VariationKind::Rotation,
        VariationKind::Scale,
        VariationKind::Process,
        VariationKind::Obliteration,
        VariationKind::Gamma,
        VariationKind::Inversion,
        VariationKind::Blur,
        VariationKind::Noise,
    ];
    /// The snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            VariationKind::Rotation => "rotation",
            VariationKind::Scale => "scale",
            VariationKind::Process => "process",
            VariationKind::Obliteration => "obliteration",
            VariationKind::Gamma => "gamma",
            VariationKind::Inversion => "inversion",
            VariationKind::Blur => "blur",
            VariationKind::Noise => "noise",
        }
    }
}

/// Which variations are on and how strong they may be. Ranges are sampled uniformly (gamma and
/// scale log-uniformly) per eye-point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VariationConfig {
    /// The kinds switched on.
    pub enabled: Vec<VariationKind>,
    /// Scale range (layout px per eye px). Default 0.8–1.25.
    pub scale_range: [f64; 2],
    /// Gamma range. Default 0.5–2.
    pub gamma_range: [f64; 2],
    /// Probability of contrast inversion. Default 0.3.
    pub inversion_probability: f64,
    /// Blur σ range, eye px. Default 0–1.5.
    pub blur_sigma_px: [f64; 2],
    /// Noise σ range, in units of full scale (1.0 = 255 grey levels). Default 0.005–0.03.
    pub noise_sigma: [f64; 2],
    /// Largest obliterated fraction of the field. Default 0.25.
    pub obliteration_max_fraction: f64,
    /// Largest line-width bias, px per side. Default 0.3.
    pub bias_px: f64,
    /// Largest corner-rounding radius, px. Default 1.0.
    pub rounding_px: f64,
    /// Largest misregistration of a layer, px. Default 0.3.
    pub misregistration_px: f64,
    /// Probability that one layer's contrast changes (half of those: vanishes). Default 0.25.
    pub layer_change_probability: f64,
    /// Amplitude of the eye-point's own illumination non-uniformity (always on). Default 0.08.
    pub illumination: f64,
    /// Sensor noise σ when [`VariationKind::Noise`] is off. Default 0.004.
    pub base_noise_sigma: f64,
}

impl VariationConfig {
    /// Every variation on at its default strength: the standard mix.
    pub fn full() -> Self {
        Self {
            enabled: VariationKind::ALL.to_vec(),
            scale_range: [0.8, 1.25],
            gamma_range: [0.5, 2.0],
            inversion_probability: 0.3,
            blur_sigma_px: [0.0, 1.5],
            noise_sigma: [0.005, 0.03],
            obliteration_max_fraction: 0.25,
            bias_px: 0.3,
            rounding_px: 1.0,
            misregistration_px: 0.3,
            layer_change_probability: 0.25,
            illumination: 0.08,
            base_noise_sigma: 0.004,
        }
    }

    /// No variation at all: the eye-point is the map's own rendering at an axis-aligned pose,
    /// with its own illumination and sensor noise.
    pub fn clean() -> Self {
        Self { enabled: Vec::new(), ..Self::full() }
    }

    /// Only `kind`, at its default strength (inversion then always applies).
    pub fn only(kind: VariationKind) -> Self {
        let mut c = Self { enabled: vec![kind], ..Self::full() };
        if kind == VariationKind::Inversion {
            c.inversion_probability = 1.0;
        }
        c
    }

    /// True when `kind` is on.
    pub fn has(&self, kind: VariationKind) -> bool {
        self.enabled.contains(&kind)
    }
}

impl Default for VariationConfig {
    fn default() -> Self {
        Self::full()
    }
}

/// What was applied to one eye-point (recorded in `truth.jsonl` as `"variation"`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AppliedVariation {
    /// Rotation, degrees.
    pub angle_deg: f64,
    /// Scale, layout px per eye px.
    pub scale: f64,
    /// Gamma exponent (1: none).
    pub gamma: f64,
    /// Contrast inverted.
    pub inverted: bool,
    /// Blur σ, eye px.
    pub blur_sigma_px: f64,
    /// Noise σ, full scale.
    pub noise_sigma: f64,
    /// Obliterated fraction of the field.
    pub obliterated_fraction: f64,
    /// Geometric process variation.
    pub process: GeometryChange,
}

fn log_uniform(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] <= r[0] {
        return r[0];
    }
    (rng.random_range(r[0].ln()..r[1].ln())).exp()
}

fn uniform(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] <= r[0] {
        r[0]
    } else {
        rng.random_range(r[0]..r[1])
    }
}

/// Draws the pose part (angle, scale) and the geometric process variation.
pub(crate) fn draw_geometry(cfg: &VariationConfig, rng: &mut ChaCha8Rng, substrate: f64) -> AppliedVariation {
    let mut v = AppliedVariation { scale: 1.0, gamma: 1.0, ..Default::default() };
    if cfg.has(VariationKind::Rotation) {
        v.angle_deg = rng.random_range(0.0..360.0);
    }
    if cfg.has(VariationKind::Scale) {
        v.scale = log_uniform(rng, cfg.scale_range);
    }
    if cfg.has(VariationKind::Process) {
        let p = &mut v.process;
        let bias = rng.random_range(-cfg.bias_px..=cfg.bias_px);
        for l in 0..LAYERS {
            p.bias_px[l] = bias + rng.random_range(-0.1..=0.1) * cfg.bias_px;
        }
        p.rounding_px = rng.random_range(0.0..=cfg.rounding_px);
        let l = rng.random_range(0..LAYERS);
        let t = rng.random_range(0.0..std::f64::consts::TAU);
        let m = rng.random_range(0.0..=cfg.misregistration_px);
        p.shift_px[l] = [m * t.cos(), m * t.sin()];
        if rng.random::<f64>() < cfg.layer_change_probability {
            let l = rng.random_range(0..LAYERS);
            // Half the time the layer's contrast vanishes (it takes the substrate's grey).
            p.layer_grey[l] = Some(if rng.random::<bool>() { substrate } else { rng.random_range(0.1..0.9) });
        }
    }
    v
}

/// Applies steps 3–9 to a rendered image (values ~0..1), in place, and returns the 8-bit result.
pub(crate) fn apply_image_variation(
    cfg: &VariationConfig,
    v: &mut AppliedVariation,
    img: &mut [f32],
    (width, height): (u32, u32),
    rng: &mut ChaCha8Rng,
) -> Vec<u8> {
    let (w, h) = (width as usize, height as usize);
    // 3. Illumination: a smooth random gain field over the eye-point.
    let (gx, gy, gxy, gr) = (
        rng.random_range(-1.0..1.0) * cfg.illumination,
        rng.random_range(-1.0..1.0) * cfg.illumination,
        rng.random_range(-1.0..1.0) * cfg.illumination,
        rng.random_range(0.0..1.0) * cfg.illumination,
    );
    for y in 0..h {
        let ny = y as f64 / h as f64 * 2.0 - 1.0;
        for x in 0..w {
            let nx = x as f64 / w as f64 * 2.0 - 1.0;
            let gain = 1.0 + gx * nx + gy * ny + gxy * nx * ny - gr * (nx * nx + ny * ny) / 2.0;
            img[y * w + x] = (img[y * w + x] as f64 * gain) as f32;
        }
    }
    // 4. Obliteration.
    if cfg.has(VariationKind::Obliteration) {
        let target = rng.random_range(0.0..=cfg.obliteration_max_fraction);
        v.obliterated_fraction = obliterate(img, width, height, target, rng);
    }
    // 5. Gamma, 6. inversion.
    if cfg.has(VariationKind::Gamma) {
        v.gamma = log_uniform(rng, cfg.gamma_range);
    }
    if cfg.has(VariationKind::Inversion) {
        v.inverted = rng.random::<f64>() < cfg.inversion_probability;
    }
    for p in img.iter_mut() {
        let mut q = (*p as f64).clamp(0.0, 1.0).powf(v.gamma);
        if v.inverted {
            q = 1.0 - q;
        }
        *p = q as f32;
    }
    // 7. Blur.
    if cfg.has(VariationKind::Blur) {
        v.blur_sigma_px = uniform(rng, cfg.blur_sigma_px);
        if v.blur_sigma_px > 0.05 {
            let buf: ImageBuffer<Luma<f32>, Vec<f32>> =
                ImageBuffer::from_raw(width, height, img.to_vec()).unwrap_or_else(|| ImageBuffer::new(width, height));
            let blurred = imageproc::filter::gaussian_blur_f32(&buf, v.blur_sigma_px as f32);
            img.copy_from_slice(blurred.as_raw());
        }
    }
    // 8. Noise.
    v.noise_sigma = if cfg.has(VariationKind::Noise) { uniform(rng, cfg.noise_sigma) } else { cfg.base_noise_sigma };
    for p in img.iter_mut() {
        let n: f64 = StandardNormal.sample(rng);
        *p += (n * v.noise_sigma) as f32;
    }
    // 9. Quantisation.
    img.iter().map(|&p| (p.clamp(0.0, 1.0) * 255.0).round() as u8).collect()
}

/// Paints blobs, rectangles and scratches of random grey until about `target` of the field is
/// covered; returns the fraction covered.
fn obliterate(img: &mut [f32], width: u32, height: u32, target: f64, rng: &mut ChaCha8Rng) -> f64 {
    let mut mask: ImageBuffer<Luma<u8>, Vec<u8>> = ImageBuffer::new(width, height);
    let total = (width as f64) * (height as f64);
    let mut covered = 0.0;
    let (wf, hf) = (width as f32, height as f32);
    let mut shapes = 0;
    // The standard mix (targets up to 25 %) stops at 40 shapes; heavy obliteration may take more.
    let cap = if target > 0.3 { 400 } else { 40 };
    while covered / total < target && shapes < cap {
        shapes += 1;
        let grey = rng.random_range(1..=255u8);
        let cx = rng.random_range(0.0..wf);
        let cy = rng.random_range(0.0..hf);
        match rng.random_range(0..3) {
            0 => {
                let rx = rng.random_range(4.0..wf * 0.18) as i32;
                let ry = rng.random_range(4.0..hf * 0.18) as i32;
                draw_filled_ellipse_mut(&mut mask, (cx as i32, cy as i32), rx, ry, Luma([grey]));
            }
            1 => {
                let rw = rng.random_range(6.0..wf * 0.35) as u32;
                let rh = rng.random_range(6.0..hf * 0.35) as u32;
                draw_filled_rect_mut(&mut mask, DrawRect::at(cx as i32, cy as i32).of_size(rw, rh), Luma([grey]));
            }
            _ => {
                let t: f32 = rng.random_range(0.0..std::f32::consts::PI);
                let len = rng.random_range(wf * 0.3..wf * 1.2);
                let half = rng.random_range(1.0..4.0f32);
                let (dx, dy) = (t.cos() * len / 2.0, t.sin() * len / 2.0);
                let (nx, ny) = (-t.sin() * half, t.cos() * half);
                let pts = [
                    Point::new((cx - dx + nx) as i32, (cy - dy + ny) as i32),
                    Point::new((cx + dx + nx) as i32, (cy + dy + ny) as i32),
                    Point::new((cx + dx - nx) as i32, (cy + dy - ny) as i32),
                    Point::new((cx - dx - nx) as i32, (cy - dy - ny) as i32),
                ];
                draw_polygon_mut(&mut mask, &pts, Luma([grey]));
            }
        }
        covered = mask.as_raw().iter().filter(|&&m| m > 0).count() as f64;
    }
    for (p, m) in img.iter_mut().zip(mask.as_raw()) {
        if *m > 0 {
            *p = *m as f32 / 255.0;
        }
    }
    covered / total
}
