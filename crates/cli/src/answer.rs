//! One eye-point in, one answer line out: the JSON fields of BRIEF §4 (and a few more), the
//! readable table row, and the picture when asked for. `locate` and `serve` share it.

use std::path::Path;
use std::time::Instant;

use serde_json::{json, Value};
use waferloc::{read_image, Localization, Localizer, Prior};

use crate::overlay::Pictures;

/// Localizes eye-points from files and turns the answers into JSON values.
pub struct Answerer<'l, 'm> {
    localizer: &'l Localizer<'m>,
    pictures: Option<Pictures>,
}

impl<'l, 'm> Answerer<'l, 'm> {
    pub fn new(localizer: &'l Localizer<'m>, pictures: Option<Pictures>) -> Self {
        Self { localizer, pictures }
    }

    /// The answer for the eye-point in `file`: never fails; a file that cannot be read or
    /// localized is an `error` answer with its message.
    pub fn answer(&mut self, file: &Path, prior: &Prior) -> Value {
        let image = match read_image(file) {
            Ok(img) => img,
            Err(e) => return error_json(&file.display().to_string(), &e.to_string(), 0.0),
        };
        let t = Instant::now();
        let answer = self.localizer.localize_with(&image, prior);
        let seconds = t.elapsed().as_secs_f64();
        let answer = match answer {
            Ok(a) => a,
            Err(e) => return error_json(&file.display().to_string(), &e.to_string(), seconds),
        };
        let mut value = answer_json(file, &answer, seconds, self.localizer.map().pixel_size_um());
        if let Some(p) = self.pictures.as_mut() {
            match p.draw(file, &image, &answer) {
                Ok(path) => value["overlay"] = json!(path.display().to_string()),
                Err(e) => value["overlay_error"] = json!(format!("{e:#}")),
            }
        }
        value
    }
}

fn answer_json(file: &Path, answer: &Localization, seconds: f64, pixel_size_um: f64) -> Value {
    let mut v = json!({
        "file": file.display().to_string(),
        "found": answer.found().is_some(),
        "status": answer.status(),
        "transform": null, "center": null, "angle_deg": null, "scale": null,
        "inliers": 0, "rms_px": null, "seconds": seconds,
    });
    match answer {
        Localization::Found(f) => {
            v["transform"] = json!(f.transform);
            v["center"] = json!(f.center);
            v["center_um"] = json!([f.center[0] * pixel_size_um, f.center[1] * pixel_size_um]);
            v["angle_deg"] = json!(f.angle_deg);
            v["scale"] = json!(f.scale);
            v["inliers"] = json!(f.inliers);
            v["rms_px"] = json!(f.rms_px);
            v["center_sd_px"] = json!(f.center_sd_px);
            v["scale_sd"] = json!(f.scale_sd);
            v["confidence"] = json!(f.confidence);
            v["false_alarm_log10"] = json!(f.false_alarm_log10);
        }
        Localization::Ambiguous { candidates } => v["candidates"] = json!(candidates),
        Localization::NotFound(reason) => v["reason"] = serde_json::to_value(reason).unwrap_or(Value::Null),
    }
    v
}

/// The answer line of an eye-point or request that could not be served: the batch goes on.
pub fn error_json(file: &str, message: &str, seconds: f64) -> Value {
    json!({
        "file": file, "found": false, "status": "error", "error": message,
        "transform": null, "center": null, "angle_deg": null, "scale": null,
        "inliers": 0, "rms_px": null, "seconds": seconds,
    })
}

/// The header of the readable table.
pub const TABLE_HEADER: &str =
    "file                                     status             x          y  ±px (1σ)    angle°   scale inliers       ms";

/// One answer as a row of the readable table.
pub fn table_row(value: &Value) -> String {
    let num = |v: &Value, digits: usize| v.as_f64().map_or("-".to_string(), |x| format!("{x:.digits$}"));
    format!(
        "{:<40} {:<10} {:>10} {:>10} {:>9} {:>9} {:>7} {:>7} {:>8.2}",
        value["file"].as_str().unwrap_or("?"),
        value["status"].as_str().unwrap_or("?"),
        num(&value["center"][0], 2),
        num(&value["center"][1], 2),
        num(&value["center_sd_px"], 2),
        num(&value["angle_deg"], 3),
        num(&value["scale"], 4),
        value["inliers"],
        value["seconds"].as_f64().unwrap_or(0.0) * 1e3
    )
}
