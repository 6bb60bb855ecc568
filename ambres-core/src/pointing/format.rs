//! [`PointingFormat`]: how one model family is asked to point, how it answers, and how its coordinates
//! map back to pixels of the original image.
//!
//! | format | name | reply | coordinate space |
//! |---|---|---|---|
//! | [`Molmo`](PointingFormat::Molmo) | `molmo` | `<point x="61.5" y="40.6" alt="cup">cup</point>`, `<points x1=… y1=… …>` | percent (0–100) of the image |
//! | [`Molmo2`](PointingFormat::Molmo2) | `molmo2` | `<points coords="1 1 460 588">cup</points>` | per mille (0–1000) of the image |
//! | [`Qwen25Vl`](PointingFormat::Qwen25Vl) | `qwen2.5-vl` | `[{"point_2d": [x, y], "label": …}]` or `bbox_2d: [x0, y0, x1, y1]` | absolute pixels of the model's resized input ([`SmartResize`]) |
//! | [`Qwen3Vl`](PointingFormat::Qwen3Vl) | `qwen3-vl` | the same JSON as Qwen2.5-VL | per mille (0–1000) of the image |
//! | [`Normalized`](PointingFormat::Normalized) | `normalized` | `{"points": [{"x": 0.41, "y": 0.62}]}` (Moondream's point answer) | fractions (0–1) of the image |
//! | [`Json`](PointingFormat::Json) | `json` | `{"points": [{"x": 12, "y": 40}]}`, schema-guided | integer pixels of the original image |
//!
//! Every parser is strict: a reply in another format, a coordinate outside its range, a number that is
//! not finite, or a box whose corners are swapped is [`Error::MalformedOutput`] with the whole text;
//! nothing is clamped, so a wrong point is never returned silently. An empty list (or Molmo's
//! `There are none.`) means the object was not found. JSON replies may sit in a Markdown code fence
//! (```` ```json … ``` ````), as the Qwen models write them.

use std::fmt;
use std::str::FromStr;

use serde::Serialize;
use serde_json::{Value, json};

use crate::decoding::Constraint;
use crate::error::{Error, Result};
use crate::pointing::{
    MAX_CONSTRAINED_POINTS, NONE_FOUND, PointReply, parse_points, point_constraint,
};
use crate::prompts;
use crate::scene::{PixelBox, Point};

/// Where a located object is: its points and, when the format gives one, its box, in pixels of the
/// original image.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
#[non_exhaustive]
pub struct Location {
    /// The points, in the order the model gave them (box centres for box-only entries).
    pub points: Vec<Point>,
    /// The first box the model gave, if any.
    #[serde(rename = "box")]
    pub bbox: Option<PixelBox>,
}

impl Location {
    /// A location of points with no box.
    pub fn from_points(points: Vec<Point>) -> Self {
        Location { points, bbox: None }
    }

    /// Adds a box.
    pub fn with_box(mut self, bbox: PixelBox) -> Self {
        self.bbox = Some(bbox);
        self
    }

    /// Whether the model found nothing.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty() && self.bbox.is_none()
    }
}

/// Qwen2-VL / Qwen2.5-VL's image resize rule (`smart_resize`): both sides rounded to a multiple of
/// `factor`, the pixel count kept within `min_pixels..=max_pixels`, the aspect ratio kept as well as
/// possible. Qwen2.5-VL's `point_2d`/`bbox_2d` are pixels of the resized image, so mapping them back
/// needs the rule the serving stack used.
///
/// The default is the published processor configuration: factor 28 (14-pixel patches merged 2 × 2),
/// `min_pixels` 3136 (56²), `max_pixels` 12 845 056 (16384 × 28²). A server started with other limits
/// (e.g. `max_pixels = 1280 × 28²`) needs [`SmartResize::with_pixels`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct SmartResize {
    factor: u32,
    min_pixels: u64,
    max_pixels: u64,
}

impl Default for SmartResize {
    fn default() -> Self {
        SmartResize {
            factor: 28,
            min_pixels: 56 * 56,
            max_pixels: 16384 * 28 * 28,
        }
    }
}

impl SmartResize {
    /// The rule with other pixel limits (factor 28).
    ///
    /// Errors ([`Error::Config`]): `min_pixels > max_pixels`, or `max_pixels` below one 28 × 28 cell.
    pub fn with_pixels(min_pixels: u64, max_pixels: u64) -> Result<Self> {
        Self::with_factor(28, min_pixels, max_pixels)
    }

    /// The rule with another factor too: Qwen3-VL's processor rounds to multiples of 32 (16-pixel patches
    /// merged 2 × 2).
    ///
    /// Errors ([`Error::Config`]): a zero factor, `min_pixels > max_pixels`, or `max_pixels` below one
    /// `factor × factor` cell.
    pub fn with_factor(factor: u32, min_pixels: u64, max_pixels: u64) -> Result<Self> {
        if factor == 0 {
            return Err(Error::config("smart resize: the factor must be at least 1"));
        }
        if min_pixels > max_pixels || max_pixels < u64::from(factor) * u64::from(factor) {
            return Err(Error::config(format!(
                "smart resize: pixel limits {min_pixels}..={max_pixels} are empty or below one {factor}×{factor} cell"
            )));
        }
        Ok(SmartResize {
            factor,
            min_pixels,
            max_pixels,
        })
    }

    /// The side every resized dimension is a multiple of.
    pub fn factor(&self) -> u32 {
        self.factor
    }

    /// The `(width, height)` the model sees for a `width × height` image.
    ///
    /// Errors ([`Error::InvalidGeometry`]): an empty image, or an aspect ratio above 200 (which the
    /// Qwen processors refuse too).
    pub fn resized(&self, width: u32, height: u32) -> Result<(u32, u32)> {
        if width == 0 || height == 0 {
            return Err(Error::geometry("smart resize of an empty image"));
        }
        let (w, h) = (f64::from(width), f64::from(height));
        if w.max(h) / w.min(h) > 200.0 {
            return Err(Error::geometry(format!(
                "smart resize: aspect ratio of {width}×{height} is above 200"
            )));
        }
        let f = f64::from(self.factor);
        // Python's round() rounds half to even.
        let round = |v: f64| (v / f).round_ties_even().max(1.0) * f;
        let (mut rw, mut rh) = (round(w), round(h));
        if rw * rh > self.max_pixels as f64 {
            let beta = (w * h / self.max_pixels as f64).sqrt();
            rw = ((w / beta / f).floor().max(1.0)) * f;
            rh = ((h / beta / f).floor().max(1.0)) * f;
        } else if rw * rh < self.min_pixels as f64 {
            let beta = (self.min_pixels as f64 / (w * h)).sqrt();
            rw = (w * beta / f).ceil() * f;
            rh = (h * beta / f).ceil() * f;
        }
        Ok((rw as u32, rh as u32))
    }
}

/// How a model family points (see the [module docs](self) for the table).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum PointingFormat {
    /// Molmo: `<point>`/`<points>` in percent; also reads Molmo 2's `coords` (the tags are unambiguous).
    Molmo,
    /// Molmo 2: `<points coords="…">` on a 0–1000 scale.
    Molmo2,
    /// Qwen2.5-VL: JSON `point_2d`/`bbox_2d` in pixels of the input resized by the given rule.
    Qwen25Vl(SmartResize),
    /// Qwen3-VL: JSON `point_2d`/`bbox_2d` on a 0–1000 scale.
    Qwen3Vl,
    /// Moondream-style `{"points":[{"x","y"}]}` in fractions 0–1 (also its detect answer
    /// `{"objects":[{"x_min","y_min","x_max","y_max"}]}`).
    Normalized,
    /// Generic schema-guided `{"points":[{"x","y"}]}` in integer pixels, for models with no native
    /// pointing; the constraint bounds each coordinate to the image.
    Json,
}

impl PointingFormat {
    /// Every format, for listings and tests.
    pub const ALL: [PointingFormat; 6] = [
        PointingFormat::Molmo,
        PointingFormat::Molmo2,
        PointingFormat::Qwen25Vl(SmartResize {
            factor: 28,
            min_pixels: 56 * 56,
            max_pixels: 16384 * 28 * 28,
        }),
        PointingFormat::Qwen3Vl,
        PointingFormat::Normalized,
        PointingFormat::Json,
    ];

    /// The format's name, as `--pointing` takes it.
    pub fn name(&self) -> &'static str {
        match self {
            PointingFormat::Molmo => "molmo",
            PointingFormat::Molmo2 => "molmo2",
            PointingFormat::Qwen25Vl(_) => "qwen2.5-vl",
            PointingFormat::Qwen3Vl => "qwen3-vl",
            PointingFormat::Normalized => "normalized",
            PointingFormat::Json => "json",
        }
    }

    /// The format a model probably speaks, from its name (e.g. a GGUF file name, a served model id, a
    /// backend's [`Vlm::name`](crate::model::Vlm::name)). The name is lower-cased and stripped of `-`,
    /// `_`, `.`, `/`, `:` and spaces, then, in this order:
    ///
    /// 1. `molmo2` → [`Molmo2`](Self::Molmo2); `molmo` → [`Molmo`](Self::Molmo);
    /// 2. `qwen3vl` → [`Qwen3Vl`](Self::Qwen3Vl); `qwen25vl` → [`Qwen25Vl`](Self::Qwen25Vl) with the
    ///    default [`SmartResize`];
    /// 3. `moondream` → [`Normalized`](Self::Normalized);
    /// 4. a name starting with `mock` (the mock backend answers in Molmo's syntax) →
    ///    [`Molmo`](Self::Molmo);
    /// 5. anything else (Gemma 3, SmolVLM, LLaVA, Qwen2-VL, …) → [`Json`](Self::Json).
    pub fn for_model(model: &str) -> PointingFormat {
        let key: String = model
            .to_lowercase()
            .chars()
            .filter(|c| !matches!(c, '-' | '_' | '.' | '/' | ':' | ' '))
            .collect();
        if key.contains("molmo2") {
            PointingFormat::Molmo2
        } else if key.contains("molmo") {
            PointingFormat::Molmo
        } else if key.contains("qwen3vl") {
            PointingFormat::Qwen3Vl
        } else if key.contains("qwen25vl") {
            PointingFormat::Qwen25Vl(SmartResize::default())
        } else if key.contains("moondream") {
            PointingFormat::Normalized
        } else if key.starts_with("mock") {
            PointingFormat::Molmo
        } else {
            PointingFormat::Json
        }
    }

    /// The locator's text after the image, for `object` in a `width × height` image.
    pub fn prompt(&self, object: &str, width: u32, height: u32) -> String {
        match self {
            PointingFormat::Molmo => prompts::locate_text(object),
            PointingFormat::Molmo2 => format!("Point to the {object}."),
            PointingFormat::Qwen25Vl(_) | PointingFormat::Qwen3Vl => {
                format!("Point to the {object}, output its coordinates in JSON format.")
            }
            PointingFormat::Normalized => format!("Point to the {object}."),
            PointingFormat::Json => format!(
                "Find the {object}. Answer with JSON {{\"points\":[{{\"x\":X,\"y\":Y}}]}}, where X is \
                 the column (0 to {}) and Y the row (0 to {}) of the {width}x{height} image, or an empty \
                 list if it is not there.",
                width.saturating_sub(1),
                height.saturating_sub(1)
            ),
        }
    }

    /// The constraint that keeps a guided model to this format for a `width × height` image (`None`
    /// when the format has none). Each allows 0 to [`MAX_CONSTRAINED_POINTS`] points and keeps every
    /// coordinate in its range, so every reply it lets through is accepted by [`PointingFormat::parse`].
    ///
    /// Errors: [`Error::InvalidGeometry`] when the resize rule refuses the size (Qwen2.5-VL).
    pub fn constraint(&self, width: u32, height: u32) -> Result<Option<Constraint>> {
        let max = MAX_CONSTRAINED_POINTS;
        Ok(Some(match self {
            PointingFormat::Molmo => point_constraint(),
            PointingFormat::Molmo2 => Constraint::Regex(molmo2_regex()),
            PointingFormat::Qwen25Vl(resize) => {
                let (rw, rh) = resize.resized(width, height)?;
                Constraint::JsonSchema(qwen_schema(rw, rh))
            }
            PointingFormat::Qwen3Vl => Constraint::JsonSchema(qwen_schema(1000, 1000)),
            PointingFormat::Normalized => Constraint::JsonSchema(json!({
                "type": "object",
                "properties": {"points": {
                    "type": "array",
                    "maxItems": max,
                    "items": {
                        "type": "object",
                        "properties": {
                            "x": {"type": "number", "minimum": 0, "maximum": 1},
                            "y": {"type": "number", "minimum": 0, "maximum": 1}
                        },
                        "required": ["x", "y"],
                        "additionalProperties": false
                    }
                }},
                "required": ["points"],
                "additionalProperties": false
            })),
            PointingFormat::Json => Constraint::JsonSchema(json!({
                "type": "object",
                "properties": {"points": {
                    "type": "array",
                    "maxItems": max,
                    "items": {
                        "type": "object",
                        "properties": {
                            "x": {"type": "integer", "minimum": 0, "maximum": width.saturating_sub(1)},
                            "y": {"type": "integer", "minimum": 0, "maximum": height.saturating_sub(1)}
                        },
                        "required": ["x", "y"],
                        "additionalProperties": false
                    }
                }},
                "required": ["points"],
                "additionalProperties": false
            })),
        }))
    }

    /// Parses a reply for a `width × height` original image into pixels of that image.
    ///
    /// Errors: [`Error::MalformedOutput`] for a reply that is not in this format, a coordinate out of
    /// range or not finite, or a box with swapped corners; [`Error::InvalidGeometry`] when the resize
    /// rule refuses the size (Qwen2.5-VL).
    pub fn parse(&self, text: &str, width: u32, height: u32) -> Result<Location> {
        let (w, h) = (width as f32, height as f32);
        match self {
            PointingFormat::Molmo => Ok(Location::from_points(
                parse_points(text)?.to_pixels(width, height),
            )),
            PointingFormat::Molmo2 => {
                let reply: PointReply = parse_points(text)?;
                if !reply.is_empty() && !reply.per_mille {
                    return Err(Error::malformed(
                        text,
                        "Molmo 2 points are `<points coords=\"…\">`, not percent `x`/`y` attributes",
                    ));
                }
                Ok(Location::from_points(reply.to_pixels(width, height)))
            }
            PointingFormat::Qwen25Vl(resize) => {
                let (rw, rh) = resize.resized(width, height)?;
                qwen_json(
                    text,
                    Scale::new(rw as f32, rh as f32, w / rw as f32, h / rh as f32),
                )
            }
            PointingFormat::Qwen3Vl => {
                qwen_json(text, Scale::new(1000.0, 1000.0, w / 1000.0, h / 1000.0))
            }
            PointingFormat::Normalized => normalized_json(text, Scale::new(1.0, 1.0, w, h)),
            PointingFormat::Json => pixel_json(text, width, height),
        }
    }

    /// The reply a model of this format gives for `points` (pixels of the original `width × height`
    /// image) of an object called `label`: what training data for the locate turn holds. The inverse of
    /// [`PointingFormat::parse`] up to the format's precision (Molmo: one decimal of percent; Molmo 2 and
    /// Qwen3-VL: whole per mille; Qwen2.5-VL: whole pixels of the resized input; normalized: three
    /// decimals; json: the pixel under the point), compact JSON, coordinates clamped to the image. No
    /// points is "not found" (`There are none.`, or an empty list).
    ///
    /// Errors: [`Error::InvalidGeometry`] for a point that is not finite, an empty image, or a size the
    /// resize rule refuses (Qwen2.5-VL).
    pub fn reply(&self, label: &str, points: &[Point], width: u32, height: u32) -> Result<String> {
        if width == 0 || height == 0 {
            return Err(Error::geometry("a pointing reply for an empty image"));
        }
        if let Some(p) = points
            .iter()
            .find(|p| !(p.x.is_finite() && p.y.is_finite()))
        {
            return Err(Error::geometry(format!(
                "point ({}, {}) is not finite",
                p.x, p.y
            )));
        }
        let (w, h) = (width as f32, height as f32);
        // Each point in `0..=max` per axis, rounded to `decimals`.
        let scaled = |max_x: f32, max_y: f32| -> Vec<(f32, f32)> {
            points
                .iter()
                .map(|p| {
                    (
                        (p.x / w * max_x).clamp(0.0, max_x),
                        (p.y / h * max_y).clamp(0.0, max_y),
                    )
                })
                .collect()
        };
        Ok(match self {
            _ if points.is_empty() && matches!(self, Self::Molmo | Self::Molmo2) => {
                NONE_FOUND.to_owned()
            }
            PointingFormat::Molmo => match scaled(100.0, 100.0).as_slice() {
                [(x, y)] => {
                    format!(r#"<point x="{x:.1}" y="{y:.1}" alt="{label}">{label}</point>"#)
                }
                many => {
                    let attributes: Vec<String> = many
                        .iter()
                        .enumerate()
                        .map(|(i, (x, y))| format!(r#"x{n}="{x:.1}" y{n}="{y:.1}""#, n = i + 1))
                        .collect();
                    format!(
                        r#"<points {} alt="{label}">{label}</points>"#,
                        attributes.join(" ")
                    )
                }
            },
            PointingFormat::Molmo2 => {
                let coords: Vec<String> = scaled(1000.0, 1000.0)
                    .iter()
                    .enumerate()
                    .map(|(i, (x, y))| format!("{} {} {}", i + 1, x.round(), y.round()))
                    .collect();
                format!(
                    r#"<points coords="1 {}">{label}</points>"#,
                    coords.join(" ")
                )
            }
            PointingFormat::Qwen25Vl(_) | PointingFormat::Qwen3Vl => {
                let (max_x, max_y) = match self {
                    PointingFormat::Qwen25Vl(resize) => {
                        let (rw, rh) = resize.resized(width, height)?;
                        (rw as f32, rh as f32)
                    }
                    _ => (1000.0, 1000.0),
                };
                // Written by hand to keep Qwen's key order (`point_2d`, then `label`).
                let label = Value::String(label.to_owned());
                let entries: Vec<String> = scaled(max_x, max_y)
                    .iter()
                    .map(|(x, y)| {
                        format!(
                            r#"{{"point_2d":[{},{}],"label":{label}}}"#,
                            x.round(),
                            y.round()
                        )
                    })
                    .collect();
                format!("[{}]", entries.join(","))
            }
            PointingFormat::Normalized => {
                let round = |v: f32| (f64::from(v) * 1000.0).round() / 1000.0;
                let entries: Vec<Value> = scaled(1.0, 1.0)
                    .iter()
                    .map(|&(x, y)| json!({"x": round(x), "y": round(y)}))
                    .collect();
                json!({ "points": entries }).to_string()
            }
            PointingFormat::Json => {
                let entries: Vec<Value> = points
                    .iter()
                    .map(|p| {
                        json!({
                            "x": p.x.clamp(0.0, w - 1.0).floor() as u32,
                            "y": p.y.clamp(0.0, h - 1.0).floor() as u32
                        })
                    })
                    .collect();
                json!({ "points": entries }).to_string()
            }
        })
    }
}

impl fmt::Display for PointingFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for PointingFormat {
    type Err = Error;

    /// A format by [`name`](PointingFormat::name); also `qwen2.5vl`, `qwen25-vl`, `qwen3vl`, `moondream`
    /// (→ `normalized`) and `molmo-2`. Case-insensitive.
    fn from_str(s: &str) -> Result<Self> {
        let key: String = s
            .to_lowercase()
            .chars()
            .filter(|c| !matches!(c, '-' | '_' | '.'))
            .collect();
        Ok(match key.as_str() {
            "molmo" => PointingFormat::Molmo,
            "molmo2" => PointingFormat::Molmo2,
            "qwen25vl" => PointingFormat::Qwen25Vl(SmartResize::default()),
            "qwen3vl" => PointingFormat::Qwen3Vl,
            "normalized" | "normalised" | "moondream" => PointingFormat::Normalized,
            "json" => PointingFormat::Json,
            _ => {
                let names: Vec<&str> = PointingFormat::ALL.iter().map(|f| f.name()).collect();
                return Err(Error::config(format!(
                    "unknown pointing format {s:?}; expected one of {}",
                    names.join(", ")
                )));
            }
        })
    }
}

fn molmo2_regex() -> String {
    const NUM: &str = r"(?:1000|[0-9]{1,3})";
    const LABEL: &str = r"[a-zA-Z0-9][a-zA-Z0-9 '\-]{0,47}";
    let mut tail = String::new();
    for i in (2..=MAX_CONSTRAINED_POINTS).rev() {
        tail = format!("(?: {i} {NUM} {NUM}{tail})?");
    }
    format!(r#"(?:There are none\.|<points coords="1 1 {NUM} {NUM}{tail}">{LABEL}</points>)"#)
}

fn qwen_schema(max_x: u32, max_y: u32) -> Value {
    let coordinate = |max: u32| json!({"type": "integer", "minimum": 0, "maximum": max});
    json!({
        "type": "array",
        "maxItems": MAX_CONSTRAINED_POINTS,
        "items": {
            "type": "object",
            "properties": {
                "point_2d": {
                    "type": "array",
                    "prefixItems": [coordinate(max_x), coordinate(max_y)],
                    "items": false,
                    "minItems": 2
                },
                "label": {"type": "string", "pattern": "^[a-zA-Z0-9 '\\-]{1,48}$"}
            },
            "required": ["point_2d", "label"],
            "additionalProperties": false
        }
    })
}

/// A reply's coordinate range (`0..=max_x`, `0..=max_y`) and the factors that take it to pixels.
#[derive(Clone, Copy)]
struct Scale {
    max_x: f32,
    max_y: f32,
    to_px_x: f32,
    to_px_y: f32,
}

impl Scale {
    fn new(max_x: f32, max_y: f32, to_px_x: f32, to_px_y: f32) -> Self {
        Scale {
            max_x,
            max_y,
            to_px_x,
            to_px_y,
        }
    }

    fn x(&self, text: &str, v: &Value) -> Result<f32> {
        coordinate(text, v, self.max_x).map(|x| x * self.to_px_x)
    }

    fn y(&self, text: &str, v: &Value) -> Result<f32> {
        coordinate(text, v, self.max_y).map(|y| y * self.to_px_y)
    }

    fn point(&self, text: &str, x: &Value, y: &Value) -> Result<Point> {
        Ok(Point::new(self.x(text, x)?, self.y(text, y)?))
    }

    fn bbox(&self, text: &str, c: [&Value; 4]) -> Result<PixelBox> {
        let (x0, y0) = (self.x(text, c[0])?, self.y(text, c[1])?);
        let (x1, y1) = (self.x(text, c[2])?, self.y(text, c[3])?);
        if x1 < x0 || y1 < y0 {
            return Err(Error::malformed(
                text,
                format!(
                    "box [{}, {}, {}, {}] has its corners swapped",
                    c[0], c[1], c[2], c[3]
                ),
            ));
        }
        PixelBox::new(x0, y0, x1, y1).map_err(|e| Error::malformed(text, e.to_string()))
    }
}

/// A JSON number in `0..=max` (JSON has no NaN or infinity, so it is finite).
fn coordinate(text: &str, v: &Value, max: f32) -> Result<f32> {
    let n = v
        .as_f64()
        .ok_or_else(|| Error::malformed(text, format!("coordinate {v} is not a number")))?;
    let x = n as f32;
    if !(x.is_finite() && (0.0..=max).contains(&x)) {
        return Err(Error::malformed(
            text,
            format!("coordinate {v} is outside 0–{max}"),
        ));
    }
    Ok(x)
}

/// The JSON value of a reply, out of a Markdown code fence when it is in one.
fn json_value(text: &str) -> Result<Value> {
    let mut body = text.trim();
    if let Some(rest) = body.strip_prefix("```") {
        let rest = rest.strip_prefix("json").unwrap_or(rest);
        body = rest
            .strip_suffix("```")
            .ok_or_else(|| Error::malformed(text, "unterminated code fence"))?
            .trim();
    }
    serde_json::from_str(body)
        .map_err(|e| Error::malformed(text, format!("not one JSON value: {e}")))
}

fn exactly<'v, const N: usize>(text: &str, v: &'v Value, key: &str) -> Result<[&'v Value; N]> {
    let items = v
        .as_array()
        .ok_or_else(|| Error::malformed(text, format!("`{key}` is not a list")))?;
    <[&Value; N]>::try_from(items.iter().collect::<Vec<_>>()).map_err(|_| {
        Error::malformed(
            text,
            format!("`{key}` has {} numbers; expected {N}", items.len()),
        )
    })
}

/// Qwen's `[{"point_2d": [x, y] | "bbox_2d": [x0, y0, x1, y1], "label": …}, …]` (one object alone is
/// read as a list of one).
fn qwen_json(text: &str, scale: Scale) -> Result<Location> {
    let value = json_value(text)?;
    let entries = match &value {
        Value::Array(items) => items.iter().collect::<Vec<_>>(),
        Value::Object(_) => vec![&value],
        _ => return Err(Error::malformed(text, "expected a JSON list of objects")),
    };
    let mut location = Location::default();
    for entry in entries {
        let object = entry
            .as_object()
            .ok_or_else(|| Error::malformed(text, "a list entry is not an object"))?;
        if let Some(key) = object
            .keys()
            .find(|k| !matches!(k.as_str(), "point_2d" | "bbox_2d" | "label"))
        {
            return Err(Error::malformed(text, format!("unexpected key `{key}`")));
        }
        let point = object
            .get("point_2d")
            .map(|p| {
                let [x, y] = exactly::<2>(text, p, "point_2d")?;
                scale.point(text, x, y)
            })
            .transpose()?;
        let bbox = object
            .get("bbox_2d")
            .map(|b| scale.bbox(text, exactly::<4>(text, b, "bbox_2d")?))
            .transpose()?;
        match (point, bbox) {
            (Some(p), _) => location.points.push(p),
            (None, Some(b)) => location.points.push(b.centre()),
            (None, None) => {
                return Err(Error::malformed(
                    text,
                    "an entry has neither `point_2d` nor `bbox_2d`",
                ));
            }
        }
        if location.bbox.is_none() {
            location.bbox = bbox;
        }
    }
    Ok(location)
}

/// `{"points": [{"x", "y"}, …]}` and/or `{"objects": [{"x_min", "y_min", "x_max", "y_max"}, …]}`.
fn normalized_json(text: &str, scale: Scale) -> Result<Location> {
    let value = json_value(text)?;
    let object = value.as_object().ok_or_else(|| {
        Error::malformed(text, "expected a JSON object with `points` or `objects`")
    })?;
    if let Some(key) = object
        .keys()
        .find(|k| !matches!(k.as_str(), "points" | "objects"))
    {
        return Err(Error::malformed(text, format!("unexpected key `{key}`")));
    }
    if object.is_empty() {
        return Err(Error::malformed(text, "expected `points` or `objects`"));
    }
    let mut location = Location::default();
    for entry in list(text, object.get("points"), "points")? {
        let [x, y] = fields(text, entry, ["x", "y"])?;
        location.points.push(scale.point(text, x, y)?);
    }
    for entry in list(text, object.get("objects"), "objects")? {
        let c = fields(text, entry, ["x_min", "y_min", "x_max", "y_max"])?;
        let b = scale.bbox(text, c)?;
        location.points.push(b.centre());
        if location.bbox.is_none() {
            location.bbox = Some(b);
        }
    }
    Ok(location)
}

/// `{"points": [{"x": int, "y": int}, …]}` in pixels, `x < width`, `y < height`.
fn pixel_json(text: &str, width: u32, height: u32) -> Result<Location> {
    let value = json_value(text)?;
    let object = value
        .as_object()
        .filter(|o| o.len() == 1 && o.contains_key("points"))
        .ok_or_else(|| Error::malformed(text, "expected exactly {\"points\": [...]}"))?;
    let mut points = Vec::new();
    for entry in list(text, object.get("points"), "points")? {
        let [x, y] = fields(text, entry, ["x", "y"])?;
        let pixel = |v: &Value, size: u32, axis: &str| -> Result<f32> {
            match v.as_u64() {
                Some(n) if n < u64::from(size) => Ok(n as f32 + 0.5),
                _ => Err(Error::malformed(
                    text,
                    format!(
                        "{axis} = {v} is not a whole pixel in 0–{}",
                        size.saturating_sub(1)
                    ),
                )),
            }
        };
        points.push(Point::new(pixel(x, width, "x")?, pixel(y, height, "y")?));
    }
    Ok(Location::from_points(points))
}

fn list<'v>(text: &str, v: Option<&'v Value>, key: &str) -> Result<&'v [Value]> {
    match v {
        None => Ok(&[]),
        Some(Value::Array(items)) => Ok(items),
        Some(_) => Err(Error::malformed(text, format!("`{key}` is not a list"))),
    }
}

fn fields<'v, const N: usize>(text: &str, v: &'v Value, keys: [&str; N]) -> Result<[&'v Value; N]> {
    let object = v
        .as_object()
        .ok_or_else(|| Error::malformed(text, "a list entry is not an object"))?;
    if let Some(extra) = object.keys().find(|k| !keys.contains(&k.as_str())) {
        return Err(Error::malformed(text, format!("unexpected key `{extra}`")));
    }
    let mut out = [&Value::Null; N];
    for (slot, key) in out.iter_mut().zip(keys) {
        *slot = object
            .get(key)
            .ok_or_else(|| Error::malformed(text, format!("missing `{key}`")))?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decoding::{CompileOptions, constraint_to_regex};
    use proptest::prelude::*;

    fn close(got: &[Point], want: &[(f32, f32)]) {
        assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
        for (p, &(x, y)) in got.iter().zip(want) {
            assert!(
                (p.x - x).abs() < 1e-3 && (p.y - y).abs() < 1e-3,
                "{got:?} vs {want:?}"
            );
        }
    }

    fn malformed(format: PointingFormat, text: &str, w: u32, h: u32) -> String {
        match format.parse(text, w, h) {
            Err(Error::MalformedOutput { text: t, reason }) => {
                assert_eq!(t, text);
                reason
            }
            other => panic!("{format} on {text:?} gave {other:?}"),
        }
    }

    const QWEN25: PointingFormat = PointingFormat::ALL[2];

    #[test]
    fn smart_resize_follows_the_published_rule() {
        let r = SmartResize::default();
        assert_eq!(r.resized(640, 480).unwrap(), (644, 476));
        assert_eq!(r.resized(4000, 3000).unwrap(), (4004, 2996));
        // Below min_pixels: scaled up; 10 × 10 → 56 × 56.
        assert_eq!(r.resized(10, 10).unwrap(), (56, 56));
        // Halves round to even as in Python: 70 / 28 = 2.5 → 2, 42 / 28 = 1.5 → 2.
        assert_eq!(r.resized(70, 42).unwrap(), (56, 56));
        assert_eq!(r.resized(300, 100).unwrap(), (308, 112));
        let small = SmartResize::with_pixels(56 * 56, 1280 * 28 * 28).unwrap();
        assert_eq!(small.resized(4000, 3000).unwrap(), (1148, 840));
        assert!(matches!(
            r.resized(201, 1),
            Err(Error::InvalidGeometry { .. })
        ));
        assert!(matches!(
            r.resized(0, 5),
            Err(Error::InvalidGeometry { .. })
        ));
        assert!(SmartResize::with_pixels(10, 5).is_err());
        assert!(SmartResize::with_pixels(1, 100).is_err());
        assert_eq!(QWEN25, PointingFormat::Qwen25Vl(SmartResize::default()));
    }

    #[test]
    fn smart_resize_with_another_factor() {
        // Qwen3-VL's 16-pixel patches merged 2 x 2: multiples of 32. 45 x 37 rounds to 32 x 32; 120 x 90
        // rounds to 128 x 96 = 12288 > 4096 pixels, so both shrink by sqrt(10800 / 4096) and floor: 64 x 32.
        let r = SmartResize::with_factor(32, 1024, 4096).unwrap();
        assert_eq!(r.factor(), 32);
        assert_eq!(r.resized(45, 37).unwrap(), (32, 32));
        assert_eq!(r.resized(120, 90).unwrap(), (64, 32));
        // 20 x 20 rounds to 32 x 32 = 1024 < 2048 pixels, so both grow by sqrt(2048 / 400) and ceil: 64 x 64.
        let grow = SmartResize::with_factor(32, 2048, 4096).unwrap();
        assert_eq!(grow.resized(20, 20).unwrap(), (64, 64));
        assert_eq!(
            SmartResize::with_factor(28, 3136, 16384 * 28 * 28).unwrap(),
            SmartResize::default()
        );
        assert!(SmartResize::with_factor(0, 1, 100).is_err());
        assert!(
            SmartResize::with_factor(32, 1, 1000).is_err(),
            "below one 32 x 32 cell"
        );
    }

    #[test]
    fn replies_golden() {
        let one = [Point::new(123.0, 40.6)];
        let two = [Point::new(20.0, 20.0), Point::new(151.0, 50.0)];
        let reply =
            |f: PointingFormat, points: &[Point]| f.reply("red block", points, 200, 100).unwrap();
        assert_eq!(
            reply(PointingFormat::Molmo, &one),
            r#"<point x="61.5" y="40.6" alt="red block">red block</point>"#
        );
        assert_eq!(
            reply(PointingFormat::Molmo, &two),
            r#"<points x1="10.0" y1="20.0" x2="75.5" y2="50.0" alt="red block">red block</points>"#
        );
        assert_eq!(
            reply(PointingFormat::Molmo2, &two),
            r#"<points coords="1 1 100 200 2 755 500">red block</points>"#
        );
        // 200 × 100 is seen as 196 × 112 by Qwen2.5-VL.
        assert_eq!(
            reply(QWEN25, &one),
            r#"[{"point_2d":[121,45],"label":"red block"}]"#
        );
        assert_eq!(
            reply(PointingFormat::Qwen3Vl, &one),
            r#"[{"point_2d":[615,406],"label":"red block"}]"#
        );
        assert_eq!(
            reply(PointingFormat::Normalized, &one),
            r#"{"points":[{"x":0.615,"y":0.406}]}"#
        );
        assert_eq!(
            reply(PointingFormat::Json, &one),
            r#"{"points":[{"x":123,"y":40}]}"#
        );
        for f in [PointingFormat::Molmo, PointingFormat::Molmo2] {
            assert_eq!(reply(f, &[]), NONE_FOUND);
        }
        assert_eq!(reply(PointingFormat::Qwen3Vl, &[]), "[]");
        assert_eq!(reply(PointingFormat::Json, &[]), r#"{"points":[]}"#);
        // Outside the image: clamped to its edge.
        assert_eq!(
            reply(PointingFormat::Molmo, &[Point::new(-5.0, 900.0)]),
            r#"<point x="0.0" y="100.0" alt="red block">red block</point>"#
        );
        let err = PointingFormat::Molmo.reply("x", &[Point::new(f32::NAN, 1.0)], 200, 100);
        assert!(matches!(err, Err(Error::InvalidGeometry { .. })), "{err:?}");
        let err = PointingFormat::Json.reply("x", &one, 0, 100);
        assert!(matches!(err, Err(Error::InvalidGeometry { .. })), "{err:?}");
    }

    #[test]
    fn molmo_golden() {
        let f = PointingFormat::Molmo;
        let l = f
            .parse(
                r#"<point x="61.5" y="40.6" alt="red block">red block</point>"#,
                200,
                100,
            )
            .unwrap();
        close(&l.points, &[(123.0, 40.6)]);
        assert_eq!(l.bbox, None);
        let l = f
            .parse(
                r#"<points x1="10.0" y1="20.0" x2="75.5" y2="50.0" alt="blocks">blocks</points>"#,
                200,
                100,
            )
            .unwrap();
        close(&l.points, &[(20.0, 20.0), (151.0, 50.0)]);
        assert!(f.parse("There are none.", 200, 100).unwrap().is_empty());
        assert_eq!(f.prompt("red block", 200, 100), "Find the red block.");
        malformed(f, r#"[{"point_2d": [1, 2], "label": "a"}]"#, 200, 100);
    }

    #[test]
    fn molmo2_golden() {
        let f = PointingFormat::Molmo2;
        let l = f
            .parse(
                r#"<points coords="1 1 250 500 2 750 900">bowls</points>"#,
                200,
                100,
            )
            .unwrap();
        close(&l.points, &[(50.0, 50.0), (150.0, 90.0)]);
        assert!(f.parse("There are none.", 200, 100).unwrap().is_empty());
        let reason = malformed(f, r#"<point x="61.5" y="40.6" alt="a">a</point>"#, 200, 100);
        assert!(reason.contains("coords"), "{reason}");
        malformed(f, r#"<points coords="1 1 1001 5">a</points>"#, 200, 100);
        assert_eq!(f.prompt("bowl", 1, 1), "Point to the bowl.");
    }

    #[test]
    fn qwen25_golden() {
        // 640 × 480 is seen as 644 × 476.
        let text = "```json\n[\n  {\"point_2d\": [322, 238], \"label\": \"red block\"}\n]\n```";
        let l = QWEN25.parse(text, 640, 480).unwrap();
        close(&l.points, &[(320.0, 240.0)]);
        let text = r#"[{"bbox_2d": [161, 119, 322, 238], "label": "green bowl"}]"#;
        let l = QWEN25.parse(text, 640, 480).unwrap();
        let b = l.bbox.unwrap();
        assert!(
            (b.x0() - 160.0).abs() < 1e-3 && (b.y1() - 240.0).abs() < 1e-3,
            "{b:?}"
        );
        close(&l.points, &[(240.0, 180.0)]);
        // One object alone, both keys, and several entries (the first box is kept).
        let text = r#"{"point_2d": [0, 476], "bbox_2d": [0, 400, 10, 476], "label": "x"}"#;
        let l = QWEN25.parse(text, 640, 480).unwrap();
        close(&l.points, &[(0.0, 480.0)]);
        assert!(l.bbox.is_some());
        assert!(QWEN25.parse("[]", 640, 480).unwrap().is_empty());
        assert!(QWEN25.prompt("cup", 1, 1).contains("JSON"));
        // Beyond the resized width (644) is out of range even though it is inside 0–1000.
        assert!(malformed(QWEN25, r#"[{"point_2d": [645, 10]}]"#, 640, 480).contains("outside"));
    }

    #[test]
    fn qwen3_golden() {
        let f = PointingFormat::Qwen3Vl;
        let l = f
            .parse(r#"[{"point_2d": [500, 250], "label": "cup"}, {"point_2d": [1000, 0], "label": "cup"}]"#, 640, 480)
            .unwrap();
        close(&l.points, &[(320.0, 120.0), (640.0, 0.0)]);
        let l = f
            .parse(
                "```json\n[{\"bbox_2d\": [100, 200, 300, 400], \"label\": \"bowl\"}]\n```",
                1000,
                500,
            )
            .unwrap();
        let b = l.bbox.unwrap();
        assert_eq!(b.to_xywh(), [100.0, 100.0, 200.0, 100.0]);
        malformed(f, r#"[{"point_2d": [1001, 0]}]"#, 640, 480);
    }

    #[test]
    fn normalized_golden() {
        let f = PointingFormat::Normalized;
        let l = f
            .parse(r#"{"points": [{"x": 0.5, "y": 0.25}]}"#, 640, 480)
            .unwrap();
        close(&l.points, &[(320.0, 120.0)]);
        let l = f
            .parse(
                r#"{"objects": [{"x_min": 0.1, "y_min": 0.2, "x_max": 0.3, "y_max": 0.6}]}"#,
                100,
                100,
            )
            .unwrap();
        close(&l.points, &[(20.0, 40.0)]);
        assert_eq!(
            l.bbox.unwrap().to_xywh().map(f32::round),
            [10.0, 20.0, 20.0, 40.0]
        );
        assert!(f.parse(r#"{"points": []}"#, 10, 10).unwrap().is_empty());
        malformed(f, r#"{"points": [{"x": 1.5, "y": 0.2}]}"#, 10, 10);
        malformed(f, r#"{"points": [{"x": 50, "y": 20}]}"#, 100, 100);
    }

    #[test]
    fn json_golden() {
        let f = PointingFormat::Json;
        let l = f
            .parse(r#"{"points":[{"x":12,"y":40},{"x":0,"y":0}]}"#, 64, 48)
            .unwrap();
        close(&l.points, &[(12.5, 40.5), (0.5, 0.5)]);
        assert!(f.parse(r#"{"points":[]}"#, 64, 48).unwrap().is_empty());
        assert!(malformed(f, r#"{"points":[{"x":64,"y":0}]}"#, 64, 48).contains("0–63"));
        malformed(f, r#"{"points":[{"x":1.5,"y":0}]}"#, 64, 48);
        malformed(f, r#"{"points":[{"x":-1,"y":0}]}"#, 64, 48);
        let prompt = f.prompt("red block", 64, 48);
        assert!(
            prompt.contains("0 to 63") && prompt.contains("0 to 47") && prompt.contains("64x48"),
            "{prompt}"
        );
    }

    #[test]
    fn bad_replies_are_typed_errors() {
        for f in PointingFormat::ALL {
            for bad in ["", "cup", "NaN", "[1, 2]", "```json\n[]", "{\"points\": 3}"] {
                malformed(f, bad, 640, 480);
            }
        }
        for f in [QWEN25, PointingFormat::Qwen3Vl] {
            // Swapped corners, NaN, wrong arity, missing coordinates, unknown keys, strings.
            assert!(
                malformed(f, r#"[{"bbox_2d": [30, 10, 20, 40]}]"#, 640, 480).contains("swapped")
            );
            malformed(f, r#"[{"bbox_2d": [10, 40, 20, 30]}]"#, 640, 480);
            malformed(f, r#"[{"point_2d": [NaN, 1]}]"#, 640, 480);
            malformed(f, r#"[{"point_2d": [1, 2, 3]}]"#, 640, 480);
            malformed(f, r#"[{"label": "cup"}]"#, 640, 480);
            malformed(f, r#"[{"point_2d": [1, 2], "score": 1}]"#, 640, 480);
            malformed(f, r#"[{"point_2d": ["1", 2]}]"#, 640, 480);
            malformed(f, r#"[{"point_2d": [-1, 2]}]"#, 640, 480);
            malformed(f, r#"[3]"#, 640, 480);
        }
        malformed(
            PointingFormat::Normalized,
            r#"{"objects": [{"x_min": 0.5, "y_min": 0.2, "x_max": 0.3, "y_max": 0.6}]}"#,
            10,
            10,
        );
        malformed(PointingFormat::Normalized, r#"{}"#, 10, 10);
        malformed(
            PointingFormat::Normalized,
            r#"{"points": [], "extra": 1}"#,
            10,
            10,
        );
        malformed(
            PointingFormat::Json,
            r#"{"points": [], "extra": 1}"#,
            10,
            10,
        );
        malformed(PointingFormat::Json, r#"{"points": [{"x": 1}]}"#, 10, 10);
        assert!(matches!(
            QWEN25.parse("[]", 201, 1),
            Err(Error::InvalidGeometry { .. })
        ));
    }

    #[test]
    fn names_round_trip_and_the_heuristic_picks_by_family() {
        for f in PointingFormat::ALL {
            assert_eq!(f.name().parse::<PointingFormat>().unwrap(), f);
            assert_eq!(f.to_string(), f.name());
        }
        assert_eq!(
            "Moondream".parse::<PointingFormat>().unwrap(),
            PointingFormat::Normalized
        );
        assert_eq!("qwen2_5_vl".parse::<PointingFormat>().unwrap(), QWEN25);
        let err = "sam".parse::<PointingFormat>().unwrap_err();
        assert!(
            matches!(&err, Error::Config { reason } if reason.contains("molmo, molmo2")),
            "{err}"
        );
        for (model, want) in [
            ("allenai/Molmo-7B-D-0924", PointingFormat::Molmo),
            ("molmo-7b-d-0924-q4_k_m.gguf", PointingFormat::Molmo),
            ("allenai/Molmo2-8B", PointingFormat::Molmo2),
            ("Qwen/Qwen2.5-VL-7B-Instruct", QWEN25),
            ("qwen2_5_vl-3b.gguf", QWEN25),
            ("Qwen/Qwen3-VL-8B-Instruct", PointingFormat::Qwen3Vl),
            ("vikhyatk/moondream2", PointingFormat::Normalized),
            ("mock:oracle", PointingFormat::Molmo),
            ("google/gemma-3-4b-it", PointingFormat::Json),
            ("HuggingFaceTB/SmolVLM-256M-Instruct", PointingFormat::Json),
            ("Qwen/Qwen2-VL-2B-Instruct", PointingFormat::Json),
            ("", PointingFormat::Json),
        ] {
            assert_eq!(PointingFormat::for_model(model), want, "{model}");
        }
    }

    /// The constraint of each format compiles, and the canonical text of a valid reply matches it.
    #[test]
    fn constraints_compile_and_accept_valid_replies() {
        let options = CompileOptions::default();
        let samples = [
            (
                PointingFormat::Molmo,
                r#"<point x="61.5" y="40.6" alt="cup">cup</point>"#.to_owned(),
            ),
            (
                PointingFormat::Molmo2,
                r#"<points coords="1 1 250 500 2 750 900">bowls</points>"#.to_owned(),
            ),
            (
                QWEN25,
                r#"[{"point_2d":[644,476],"label":"red block"}]"#.to_owned(),
            ),
            (
                PointingFormat::Qwen3Vl,
                r#"[{"point_2d":[1000,0],"label":"cup"}]"#.to_owned(),
            ),
            (
                PointingFormat::Normalized,
                r#"{"points":[{"x":0.5,"y":1}]}"#.to_owned(),
            ),
            (
                PointingFormat::Json,
                r#"{"points":[{"x":639,"y":479}]}"#.to_owned(),
            ),
        ];
        for (f, text) in samples {
            let constraint = f.constraint(640, 480).unwrap().unwrap();
            let regex = constraint_to_regex(&constraint, &options).unwrap();
            let re = regex_automata::meta::Regex::new(&format!("^(?:{regex})$")).unwrap();
            assert!(re.is_match(&text), "{f}: {text}");
            f.parse(&text, 640, 480).unwrap();
        }
        // The bounds are the image's (Json) and the resized input's (Qwen2.5-VL).
        let json = PointingFormat::Json.constraint(640, 480).unwrap().unwrap();
        let re = regex_automata::meta::Regex::new(&format!(
            "^(?:{})$",
            constraint_to_regex(&json, &options).unwrap()
        ))
        .unwrap();
        assert!(!re.is_match(r#"{"points":[{"x":640,"y":0}]}"#));
        let qwen = QWEN25.constraint(640, 480).unwrap().unwrap();
        let re = regex_automata::meta::Regex::new(&format!(
            "^(?:{})$",
            constraint_to_regex(&qwen, &options).unwrap()
        ))
        .unwrap();
        assert!(!re.is_match(r#"[{"point_2d":[645,0],"label":"a"}]"#));
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

        #[test]
        fn every_reply_parses_back_to_its_points(
            points in proptest::collection::vec((0f32..1.0, 0f32..1.0), 0..=MAX_CONSTRAINED_POINTS),
            w in 1u32..3000,
            h in 1u32..3000,
        ) {
            let points: Vec<Point> = points
                .iter()
                .map(|&(x, y)| Point::new(x * w as f32, y * h as f32))
                .collect();
            for f in PointingFormat::ALL {
                let Ok(text) = f.reply("red block", &points, w, h) else {
                    // Only the resize rule refuses sizes (an aspect ratio above 200).
                    prop_assert!(matches!(f, PointingFormat::Qwen25Vl(_)));
                    continue;
                };
                let back = f.parse(&text, w, h).map_err(|e| TestCaseError::fail(format!("{f} {text:?}: {e}")))?;
                prop_assert_eq!(back.points.len(), points.len(), "{} {:?}", f, text);
                // The format's precision, in pixels, plus float noise.
                let (tx, ty) = match f {
                    PointingFormat::Molmo => (0.0005 * w as f32, 0.0005 * h as f32),
                    PointingFormat::Molmo2 | PointingFormat::Qwen3Vl => (0.0005 * w as f32, 0.0005 * h as f32),
                    PointingFormat::Qwen25Vl(r) => {
                        let (rw, rh) = r.resized(w, h).unwrap();
                        (0.5 * w as f32 / rw as f32, 0.5 * h as f32 / rh as f32)
                    }
                    PointingFormat::Normalized => (0.0005 * w as f32, 0.0005 * h as f32),
                    _ => (0.5, 0.5),
                };
                for (p, q) in points.iter().zip(&back.points) {
                    prop_assert!(
                        (p.x - q.x).abs() <= tx + 0.01 && (p.y - q.y).abs() <= ty + 0.01,
                        "{} {:?}: {:?} → {:?}", f, text, p, q
                    );
                }
            }
        }

        #[test]
        fn arbitrary_text_never_panics(text in any::<String>(), w in 0u32..3000, h in 0u32..3000) {
            for f in PointingFormat::ALL {
                let _ = f.parse(&text, w, h);
            }
        }

        #[test]
        fn json_like_text_never_panics(
            text in r#"(\[|\]|\{|\}|"point_2d"|"bbox_2d"|"points"|"objects"|"x"|"y"|"x_min"|"label"|:|,|-?[0-9]{1,4}(\.[0-9])?|1e999|```json|```| )*"#,
            w in 1u32..3000,
            h in 1u32..3000,
        ) {
            for f in PointingFormat::ALL {
                if let Ok(l) = f.parse(&text, w, h) {
                    for p in &l.points {
                        prop_assert!(p.x.is_finite() && p.y.is_finite());
                        prop_assert!(p.x >= 0.0 && p.y >= 0.0 && p.x <= w as f32 && p.y <= h as f32, "{f} {text:?} {p:?}");
                    }
                }
            }
        }

        #[test]
        fn every_molmo2_text_the_regex_allows_parses(
            text in proptest::string::string_regex(&molmo2_regex()).unwrap()
        ) {
            prop_assert!(PointingFormat::Molmo2.parse(&text, 100, 100).is_ok(), "{text:?}");
        }

        #[test]
        fn generated_replies_map_back_inside_the_image(
            pts in prop::collection::vec((0u32..=1000, 0u32..=1000), 0..5),
            w in 1u32..2000,
            h in 1u32..2000,
        ) {
            prop_assume!(w.max(h) / w.min(h) < 200);
            let (rw, rh) = SmartResize::default().resized(w, h).unwrap();
            let qwen3: Vec<Value> = pts.iter().map(|&(x, y)| json!({"point_2d": [x, y], "label": "o"})).collect();
            let qwen25: Vec<Value> = pts
                .iter()
                .map(|&(x, y)| json!({"point_2d": [x * rw / 1000, y * rh / 1000], "label": "o"}))
                .collect();
            let normalized = json!({"points": pts.iter().map(|&(x, y)| json!({"x": f64::from(x) / 1000.0, "y": f64::from(y) / 1000.0})).collect::<Vec<_>>()});
            let pixels = json!({"points": pts.iter().map(|&(x, y)| json!({"x": x * (w - 1) / 1000, "y": y * (h - 1) / 1000})).collect::<Vec<_>>()});
            for (f, text) in [
                (PointingFormat::Qwen3Vl, Value::Array(qwen3).to_string()),
                (QWEN25, Value::Array(qwen25).to_string()),
                (PointingFormat::Normalized, normalized.to_string()),
                (PointingFormat::Json, pixels.to_string()),
            ] {
                let l = f.parse(&text, w, h).unwrap();
                prop_assert_eq!(l.points.len(), pts.len());
                for (p, &(x, y)) in l.points.iter().zip(&pts) {
                    prop_assert!(p.x >= 0.0 && p.y >= 0.0 && p.x <= w as f32 && p.y <= h as f32);
                    // Within the generator's rounding: a step of 1/1000, a resized pixel, and for the
                    // integer-pixel form up to two pixels (truncation to 0..size-1, then the pixel centre).
                    let tol_x = w as f32 / rw as f32 + w as f32 / 1000.0 + 2.0;
                    let tol_y = h as f32 / rh as f32 + h as f32 / 1000.0 + 2.0;
                    prop_assert!((p.x - x as f32 / 1000.0 * w as f32).abs() <= tol_x, "{f} {p:?}");
                    prop_assert!((p.y - y as f32 / 1000.0 * h as f32).abs() <= tol_y, "{f} {p:?}");
                }
            }
        }
    }
}
