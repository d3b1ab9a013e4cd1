//! Property tests: away from the borders and without the cap, the detector's output moves with the
//! image under integer translations and 90° rotations, and ignores contrast inversion.

use proptest::prelude::*;
use waferloc_features::{detect_corners, Corner, DetectorConfig, GrayImage};

const SIDE: usize = 96;

/// A canvas of axis-aligned rectangles with random grey levels, lightly blurred by box
/// integration (each pixel averages 4 × 4 sub-samples), so corners are sub-pixel and smooth.
fn canvas(rects: &[(f32, f32, f32, f32, f32)], side: usize) -> Vec<f32> {
    let mut img = vec![40.0f32; side * side];
    for y in 0..side {
        for x in 0..side {
            let mut acc = 0.0;
            for sy in 0..4 {
                for sx in 0..4 {
                    let (px, py) = (x as f32 - 0.5 + (sx as f32 + 0.5) / 4.0, y as f32 - 0.5 + (sy as f32 + 0.5) / 4.0);
                    let mut v = 40.0;
                    for &(x0, y0, w, h, g) in rects {
                        if px >= x0 && px < x0 + w && py >= y0 && py < y0 + h {
                            v = g;
                        }
                    }
                    acc += v;
                }
            }
            img[y * side + x] = acc / 16.0;
        }
    }
    img
}

fn rects() -> impl Strategy<Value = Vec<(f32, f32, f32, f32, f32)>> {
    prop::collection::vec((4.0..80.0f32, 4.0..80.0f32, 8.0..30.0f32, 8.0..30.0f32, 90.0..230.0f32), 2..7)
}

fn uncapped() -> DetectorConfig {
    DetectorConfig { max_per_cell: usize::MAX, ..DetectorConfig::default() }
}

/// Corners at least `m` px inside a `side`-wide image.
fn inner(c: &[Corner], side: f32, m: f32) -> Vec<[f32; 3]> {
    let mut v: Vec<[f32; 3]> = c
        .iter()
        .filter(|c| c.x >= m && c.y >= m && c.x <= side - 1.0 - m && c.y <= side - 1.0 - m)
        .map(|c| [c.x, c.y, c.strength])
        .collect();
    v.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    v
}

/// The same corner sets, up to float rounding (compared as sets: order may differ on near-ties).
fn same(a: &[[f32; 3]], b: &[[f32; 3]]) -> bool {
    let close = |p: &[f32; 3], q: &[f32; 3]| {
        (p[0] - q[0]).abs() < 1e-3 && (p[1] - q[1]).abs() < 1e-3 && (p[2] - q[2]).abs() < 1e-3 * p[2].abs().max(1.0)
    };
    a.len() == b.len() && a.iter().all(|p| b.iter().any(|q| close(p, q)))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn inversion_leaves_corners_unchanged(r in rects()) {
        let img = canvas(&r, SIDE);
        let inv: Vec<f32> = img.iter().map(|v| 255.0 - v).collect();
        let a = detect_corners(&GrayImage::new(SIDE as u32, SIDE as u32, img).unwrap(), &uncapped()).unwrap();
        let b = detect_corners(&GrayImage::new(SIDE as u32, SIDE as u32, inv).unwrap(), &uncapped()).unwrap();
        prop_assert!(same(&inner(&a, SIDE as f32, 12.0), &inner(&b, SIDE as f32, 12.0)));
    }

    #[test]
    fn corners_rotate_with_the_image(r in rects()) {
        let img = canvas(&r, SIDE);
        // Rotate by 90° clockwise: new(x, y) = old(y, side − 1 − x)... so old (x, y) → new (side − 1 − y, x).
        let mut rot = vec![0f32; SIDE * SIDE];
        for y in 0..SIDE {
            for x in 0..SIDE {
                rot[x * SIDE + (SIDE - 1 - y)] = img[y * SIDE + x];
            }
        }
        let a = detect_corners(&GrayImage::new(SIDE as u32, SIDE as u32, img).unwrap(), &uncapped()).unwrap();
        let b = detect_corners(&GrayImage::new(SIDE as u32, SIDE as u32, rot).unwrap(), &uncapped()).unwrap();
        let moved: Vec<Corner> = a.iter().map(|c| Corner { x: SIDE as f32 - 1.0 - c.y, y: c.x, ..*c }).collect();
        prop_assert!(same(&inner(&moved, SIDE as f32, 12.0), &inner(&b, SIDE as f32, 12.0)));
    }

    #[test]
    fn corners_move_with_integer_translations(r in rects(), dx in 0usize..9, dy in 0usize..9) {
        let big = canvas(&r, SIDE + 8);
        let crop = |ox: usize, oy: usize| -> Vec<f32> {
            (0..SIDE).flat_map(|y| (0..SIDE).map(move |x| (x, y))).map(|(x, y)| big[(y + oy) * (SIDE + 8) + x + ox]).collect()
        };
        let a = detect_corners(&GrayImage::new(SIDE as u32, SIDE as u32, crop(0, 0)).unwrap(), &uncapped()).unwrap();
        let b = detect_corners(&GrayImage::new(SIDE as u32, SIDE as u32, crop(dx, dy)).unwrap(), &uncapped()).unwrap();
        let moved: Vec<Corner> = a.iter().map(|c| Corner { x: c.x - dx as f32, y: c.y - dy as f32, ..*c }).collect();
        prop_assert!(same(&inner(&moved, SIDE as f32, 20.0), &inner(&b, SIDE as f32, 20.0)));
    }
}
