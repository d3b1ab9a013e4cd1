//! `waferloc serve`: the map stays loaded; requests arrive as JSON lines on stdin and answers
//! leave as JSON lines on stdout, one per request, in order, flushed at once.

use std::io::{BufRead, Write};
use std::path::PathBuf;

use anyhow::{Context, Result};
use serde::Deserialize;
use serde_json::{json, Value};
use waferloc::{Localizer, Prior, Region, WaferMap, Window};

use crate::answer::{error_json, Answerer};
use crate::{parse_window, SearchArgs};

/// One request line.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Request {
    /// The eye-point image.
    eye: PathBuf,
    /// Echoed in the answer.
    #[serde(default)]
    id: Option<Value>,
    /// `[x0, y0, x1, y1]`, map px.
    #[serde(default)]
    region: Option<[f64; 4]>,
    /// `"A±D"` or `[A, D]`.
    #[serde(default)]
    angle_deg: Option<WindowSpec>,
    /// `"S±D"` or `[S, D]`.
    #[serde(default)]
    scale: Option<WindowSpec>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum WindowSpec {
    Text(String),
    Pair([f64; 2]),
}

impl WindowSpec {
    fn window(&self) -> Result<Window, String> {
        match self {
            WindowSpec::Text(s) => parse_window(s),
            // Checked with the rest of the prior.
            WindowSpec::Pair([c, d]) => Ok(Window::new(*c, *d)),
        }
    }
}

/// The prior of a request: its own fields, else the server's defaults.
fn prior_of(req: &Request, defaults: &Prior) -> Result<Prior, String> {
    let region = match req.region {
        Some([x0, y0, x1, y1]) => Some(Region::new(x0, y0, x1, y1)),
        None => defaults.region,
    };
    let angle_deg = req.angle_deg.as_ref().map(WindowSpec::window).transpose()?.or(defaults.angle_deg);
    let scale = req.scale.as_ref().map(WindowSpec::window).transpose()?.or(defaults.scale);
    let prior = Prior { region, angle_deg, scale };
    prior.validate().map_err(|e| e.to_string())?;
    Ok(prior)
}

pub fn run(map: &WaferMap, search: &SearchArgs) -> Result<()> {
    let config = search.config();
    let localizer = Localizer::new(map, config).context("bad --bases")?;
    let defaults = search.prior();
    defaults.validate().context("bad prior")?;
    let mut answerer = Answerer::new(&localizer, None);
    let stdin = std::io::stdin().lock();
    let mut out = std::io::stdout().lock();
    for (n, line) in stdin.lines().enumerate() {
        let line = line.context("cannot read stdin")?;
        if line.trim().is_empty() {
            continue;
        }
        let answer = match serde_json::from_str::<Request>(&line) {
            Err(e) => error_json("", &format!("request {}: {e}", n + 1), 0.0),
            Ok(req) => {
                let mut a = match prior_of(&req, &defaults) {
                    Ok(prior) => answerer.answer(&req.eye, &prior),
                    Err(e) => error_json(&req.eye.display().to_string(), &e, 0.0),
                };
                if let Some(id) = req.id {
                    a["id"] = id;
                }
                a
            }
        };
        writeln!(out, "{}", json!(answer))?;
        out.flush()?;
    }
    Ok(())
}
