//! Detection over images too large to hold: tile by tile, with overlapping margins.

use crate::{detect_corners, Corner, DetectorConfig, FeatureError, GrayImage};

/// Detects corners over a `width × height` image read through `tile(x0, y0, w, h)`, which must
/// return that rectangle of the image. Tiles are `tile_px` square (rounded up to whole cells) and
/// read with a margin, so every corner is found by the tile whose core holds it, exactly as if
/// the image were read whole, up to the per-image noise floor. Corners come out in map px,
/// ordered by tile then strength.
///
/// # Runtime
/// O(width·height), holding one tile with its margins at a time.
pub fn detect_corners_tiled<F>(
    width: u32,
    height: u32,
    tile_px: u32,
    cfg: &DetectorConfig,
    mut tile: F,
) -> Result<Vec<Corner>, FeatureError>
where
    F: FnMut(u32, u32, u32, u32) -> Result<GrayImage, FeatureError>,
{
    cfg.validate()?;
    let cell = cfg.cell_px.max(1);
    let core = tile_px.div_ceil(cell).max(1) * cell;
    let margin = cfg.border_px
        + 4 * (cfg.integration_sigma_px.ceil() as u32)
        + cfg.nms_radius_px
        + cfg.normalization_radius_px
        + 4;
    let mut out = Vec::new();
    let mut y0 = 0;
    while y0 < height {
        let mut x0 = 0;
        while x0 < width {
            let (cw, ch) = (core.min(width - x0), core.min(height - y0));
            let (rx0, ry0) = (x0.saturating_sub(margin), y0.saturating_sub(margin));
            let (rx1, ry1) = ((x0 + cw + margin).min(width), (y0 + ch + margin).min(height));
            let img = tile(rx0, ry0, rx1 - rx0, ry1 - ry0)?;
            // The cap applies afterwards, on the global cell grid.
            let corners = detect_corners(&img, &DetectorConfig { max_per_cell: usize::MAX, ..cfg.clone() })?;
            let mut kept: Vec<Corner> = corners
                .into_iter()
                .map(|c| Corner { x: c.x + rx0 as f32, y: c.y + ry0 as f32, ..c })
                .filter(|c| {
                    let b = cfg.border_px as f32;
                    c.x >= x0 as f32 - 0.5
                        && c.x < (x0 + cw) as f32 - 0.5
                        && c.y >= y0 as f32 - 0.5
                        && c.y < (y0 + ch) as f32 - 0.5
                        && c.x >= b
                        && c.y >= b
                        && c.x < (width - cfg.border_px) as f32
                        && c.y < (height - cfg.border_px) as f32
                })
                .collect();
            cap_global(&mut kept, cfg);
            out.extend(kept);
            x0 += core;
        }
        y0 += core;
    }
    Ok(out)
}

/// The per-cell cap on the global cell grid.
fn cap_global(corners: &mut Vec<Corner>, cfg: &DetectorConfig) {
    let c = cfg.cell_px as f32;
    corners.sort_by(|a, b| b.strength.total_cmp(&a.strength));
    let mut counts = std::collections::HashMap::new();
    corners.retain(|k| {
        let key = ((k.x + 0.5) / c).floor() as i64 * 1_000_003 + ((k.y + 0.5) / c).floor() as i64;
        let n = counts.entry(key).or_insert(0usize);
        *n += 1;
        *n <= cfg.max_per_cell
    });
}
