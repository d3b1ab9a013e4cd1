//! Exact truth: each eye-point's transform is checked by registering the eye-point, rendered
//! without variation, against the map raster with a full similarity (Gauss–Newton on intensities,
//! Catmull–Rom interpolation of the map), and comparing the fitted pose with the truth.

use nalgebra::{Matrix4, Vector4};
use waferloc_synth::{Pose, SynthConfig, VariationConfig, VariationKind, Wafer};

/// Catmull–Rom interpolation of `img` (w × h, row major) at `(x, y)`, with its gradient.
fn sample(img: &[f32], w: usize, h: usize, x: f64, y: f64) -> Option<(f64, f64, f64)> {
    let (ix, iy) = (x.floor() as isize, y.floor() as isize);
    if ix < 1 || iy < 1 || ix + 2 >= w as isize || iy + 2 >= h as isize {
        return None;
    }
    let (tx, ty) = (x - ix as f64, y - iy as f64);
    let weights = |t: f64| {
        let (t2, t3) = (t * t, t * t * t);
        (
            [-0.5 * t3 + t2 - 0.5 * t, 1.5 * t3 - 2.5 * t2 + 1.0, -1.5 * t3 + 2.0 * t2 + 0.5 * t, 0.5 * t3 - 0.5 * t2],
            [-1.5 * t2 + 2.0 * t - 0.5, 4.5 * t2 - 5.0 * t, -4.5 * t2 + 4.0 * t + 0.5, 1.5 * t2 - t],
        )
    };
    let ((wx, dwx), (wy, dwy)) = (weights(tx), weights(ty));
    let (mut v, mut gx, mut gy) = (0.0, 0.0, 0.0);
    for j in 0..4 {
        for i in 0..4 {
            let p = img[(iy + j as isize - 1) as usize * w + (ix + i as isize - 1) as usize] as f64;
            v += wx[i] * wy[j] * p;
            gx += dwx[i] * wy[j] * p;
            gy += wx[i] * dwy[j] * p;
        }
    }
    Some((v, gx, gy))
}

#[test]
fn every_transform_is_exact_to_a_hundredth_of_a_pixel() {
    // No variation but the pose; no noise, no illumination, so intensities agree.
    let variation = VariationConfig {
        enabled: vec![VariationKind::Rotation, VariationKind::Scale],
        illumination: 0.0,
        base_noise_sigma: 0.0,
        ..VariationConfig::full()
    };
    let config = SynthConfig {
        map_size: (1024, 1024),
        negative_fraction: 0.0,
        variation,
        map_noise_sigma: 0.0,
        map_illumination: 0.0,
        ..SynthConfig::default()
    };
    let wafer = Wafer::new(config);
    let (mw, mh) = (1024usize, 1024usize);
    let map: Vec<f32> = wafer.render_map(0, 0, mw as u32, mh as u32).into_iter().map(f32::from).collect();
    let mut checked = 0;
    for i in 0..12 {
        let eye = wafer.eye_point(i);
        let t = eye.truth.transform.expect("on the map");
        let (w, h) = (eye.width as usize, eye.height as usize);
        // Start a little off the truth and let the fit come back.
        let mut p = Vector4::new(t[0] * 1.003, t[1] + 0.002, t[2] + 0.4, t[3] - 0.3);
        let mut informative = 0.0;
        for _ in 0..12 {
            let mut jtj = Matrix4::<f64>::zeros();
            let mut jtr = Vector4::<f64>::zeros();
            informative = 0.0;
            for y in (2..h - 2).step_by(1) {
                for x in 2..w - 2 {
                    let (xf, yf) = (x as f64, y as f64);
                    let (gx_map, gy_map) = (p[0] * xf - p[1] * yf + p[2], p[1] * xf + p[0] * yf + p[3]);
                    let Some((m, dx, dy)) = sample(&map, mw, mh, gx_map, gy_map) else { continue };
                    let r = eye.pixels[y * w + x] as f64 - m;
                    let j = Vector4::new(dx * xf + dy * yf, -dx * yf + dy * xf, dx, dy);
                    jtj += j * j.transpose();
                    jtr += j * r;
                    informative += dx * dx + dy * dy;
                }
            }
            let Some(step) = jtj.lu().solve(&jtr) else { break };
            p += step;
        }
        if informative < 1e4 {
            continue; // A blank eye-point has nothing to register.
        }
        let fit = Pose { a: p[0], b: p[1], tx: p[2], ty: p[3] };
        let truth = Pose { a: t[0], b: t[1], tx: t[2], ty: t[3] };
        // RMS over the field of the distance between where the fit and the truth put each pixel.
        let mut sq = 0.0;
        let n = 16;
        for j in 0..n {
            for k in 0..n {
                let (x, y) =
                    (k as f64 / (n - 1) as f64 * (w as f64 - 1.0), j as f64 / (n - 1) as f64 * (h as f64 - 1.0));
                let (a, b) = (fit.apply(x, y), truth.apply(x, y));
                sq += (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
            }
        }
        let rms = (sq / (n * n) as f64).sqrt();
        let centre = {
            let (a, b) = (
                fit.apply((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0),
                truth.apply((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0),
            );
            (a[0] - b[0]).hypot(a[1] - b[1])
        };
        assert!(
            rms <= 0.01 && centre <= 0.01,
            "eye-point {i}: fitted pose off the truth by {rms:.4} px RMS, {centre:.4} px at the centre"
        );
        checked += 1;
    }
    assert!(checked >= 8, "only {checked} eye-points had structure to register");
}
