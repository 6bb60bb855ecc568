//! `CLIPImageProcessor`'s preprocessing, from `preprocessor_config.json`: resize (the shortest edge, or to a
//! fixed size) with PIL's resampling, centre crop, rescale, normalize, channels first.
//!
//! The resampling is PIL's (`crate::imageops`), what `transformers` calls, so the pixel values are
//! bit-identical to the reference's; the tests check them against values PIL computed.
//!
//! A shortest-edge resize keeps the aspect ratio, so a very elongated image would need a huge intermediate
//! image (a 1×60,000 image at `shortest_edge: 336` is 336×20,160,000): a resize to more than
//! [`MAX_RESIZED_PIXELS`] pixels is refused with [`Error::Image`].

use std::path::Path;

use ambres_core::Error;
use image::RgbImage;
use serde_json::Value;

use crate::folder::{FolderJson, Keys};
use crate::imageops::{Filter, PixelScale, resample};

/// The most pixels a resize may produce (4096×4096; at `shortest_edge: 336` an aspect ratio up to about
/// 148:1). Larger resizes are an [`Error::Image`].
pub(crate) const MAX_RESIZED_PIXELS: u64 = 1 << 24;

/// How the image is resized before the crop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Resize {
    /// The shortest edge to this length, the other by the aspect ratio (truncated).
    ShortestEdge(u32),
    /// To exactly this height and width.
    Exact { height: u32, width: u32 },
}

/// The preprocessing of one model.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Preprocess {
    pub(crate) resize: Option<(Resize, Filter)>,
    /// Centre crop to (height, width).
    pub(crate) crop: Option<(u32, u32)>,
    pub(crate) scale: PixelScale,
    /// The side of the square the vision tower takes.
    pub(crate) side: u32,
}

fn size_of(keys: &Keys<'_>, key: &str) -> Result<Option<Value>, Error> {
    Ok(keys.get(key).cloned())
}

fn positive(path: &Path, key: &str, v: Option<&Value>) -> Result<u32, Error> {
    v.and_then(Value::as_u64)
        .and_then(|n| u32::try_from(n).ok())
        .filter(|&n| n > 0)
        .ok_or_else(|| Error::model_file(path, format!("`{key}` must be a positive integer")))
}

impl Preprocess {
    /// Reads `preprocessor_config.json` in `dir` (required) for a tower that takes `side`×`side` images.
    /// Absent keys take `CLIPImageProcessor`'s defaults (resize the shortest edge to 224, bicubic, centre
    /// crop 224, rescale 1/255, CLIP mean and std).
    pub(crate) fn read(dir: &Path, side: usize) -> Result<Self, Error> {
        let config = FolderJson::required(dir, "preprocessor_config.json", "llava-hf")?;
        let path = config.path.as_path();
        let keys = config.keys();
        let side = u32::try_from(side)
            .map_err(|_| Error::model_file(path, "the vision tower's image size is too large"))?;
        let resize = if keys.bool_or("do_resize", true)? {
            let filter = Filter::read(&keys)?;
            let size = size_of(&keys, "size")?;
            let resize = match size.as_ref() {
                None => Resize::ShortestEdge(224),
                Some(Value::Number(_)) => {
                    Resize::ShortestEdge(positive(path, "size", size.as_ref())?)
                }
                Some(Value::Object(o)) if o.contains_key("shortest_edge") => Resize::ShortestEdge(
                    positive(path, "size.shortest_edge", o.get("shortest_edge"))?,
                ),
                Some(Value::Object(o)) => Resize::Exact {
                    height: positive(path, "size.height", o.get("height"))?,
                    width: positive(path, "size.width", o.get("width"))?,
                },
                Some(_) => {
                    return Err(Error::model_file(
                        path,
                        "`size` must be a number, {shortest_edge} or {height, width}",
                    ));
                }
            };
            Some((resize, filter))
        } else {
            None
        };
        let crop = if keys.bool_or("do_center_crop", true)? {
            let crop = size_of(&keys, "crop_size")?;
            Some(match crop.as_ref() {
                None => (224, 224),
                Some(Value::Number(_)) => {
                    let n = positive(path, "crop_size", crop.as_ref())?;
                    (n, n)
                }
                Some(Value::Object(o)) => (
                    positive(path, "crop_size.height", o.get("height"))?,
                    positive(path, "crop_size.width", o.get("width"))?,
                ),
                Some(_) => {
                    return Err(Error::model_file(
                        path,
                        "`crop_size` must be a number or {height, width}",
                    ));
                }
            })
        } else {
            None
        };
        let scale = PixelScale::read(&keys)?;
        let out = match (crop, resize) {
            (Some(c), _) => Some(c),
            (None, Some((Resize::Exact { height, width }, _))) => Some((height, width)),
            (None, _) => None,
        };
        if out != Some((side, side)) {
            return Err(Error::model_file(
                path,
                format!(
                    "the preprocessing gives {} images, but the vision tower takes {side}x{side}",
                    out.map_or("variable-size".to_owned(), |(h, w)| format!("{w}x{h}"))
                ),
            ));
        }
        Ok(Preprocess {
            resize,
            crop,
            scale,
            side,
        })
    }

    /// `image` as pixel values `[3, side, side]`, channels first, row-major.
    pub(crate) fn pixels(&self, image: &RgbImage) -> Result<Vec<f32>, Error> {
        if image.width() == 0 || image.height() == 0 {
            return Err(Error::image("the image is empty", None));
        }
        let resized = match self.resize {
            None => image.clone(),
            Some((resize, filter)) => {
                let (w, h) = (image.width(), image.height());
                let (height, width) = match resize {
                    Resize::Exact { height, width } => (height, width),
                    Resize::ShortestEdge(short) => {
                        let (s, l) = (w.min(h), w.max(h));
                        let long = (f64::from(short) * f64::from(l) / f64::from(s)).floor();
                        if long * f64::from(short) > MAX_RESIZED_PIXELS as f64 {
                            return Err(Error::image(
                                format!(
                                    "a {w}x{h} image resized to a shortest edge of {short} would be \
                                     {long} pixels long, more than {MAX_RESIZED_PIXELS} pixels in all \
                                     (aspect ratio too extreme)"
                                ),
                                None,
                            ));
                        }
                        let long = long as u32;
                        if w <= h { (long, short) } else { (short, long) }
                    }
                };
                resample(image, width.max(1), height.max(1), filter)
            }
        };
        let (crop_h, crop_w) = self.crop.unwrap_or((resized.height(), resized.width()));
        let top = (i64::from(resized.height()) - i64::from(crop_h)).div_euclid(2);
        let left = (i64::from(resized.width()) - i64::from(crop_w)).div_euclid(2);
        let side = self.side as usize;
        let mut out = vec![0.0f32; 3 * side * side];
        for y in 0..crop_h as usize {
            for x in 0..crop_w as usize {
                let (sy, sx) = (top + y as i64, left + x as i64);
                // Outside the resized image (a crop larger than it) the reference pads with zeros.
                let pixel = if sy >= 0
                    && sx >= 0
                    && sy < i64::from(resized.height())
                    && sx < i64::from(resized.width())
                {
                    resized.get_pixel(sx as u32, sy as u32).0
                } else {
                    [0; 3]
                };
                for c in 0..3 {
                    out[(c * side + y) * side + x] = self.scale.value(pixel[c], c);
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, json: &str) {
        std::fs::write(dir.join("preprocessor_config.json"), json).unwrap();
    }

    #[test]
    fn shortest_edge_resize_then_centre_crop_then_normalize() {
        let dir = tempfile::tempdir().unwrap();
        write(
            dir.path(),
            r#"{"size": {"shortest_edge": 4}, "crop_size": {"height": 4, "width": 4},
                "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.25, 1.0]}"#,
        );
        let p = Preprocess::read(dir.path(), 4).unwrap();
        // A 12x4 image, already 4 high: the width stays 12, the crop keeps columns 4..8.
        let image = RgbImage::from_fn(12, 4, |x, _| {
            image::Rgb([if (4..8).contains(&x) { 255 } else { 0 }, 0, 255])
        });
        let v = p.pixels(&image).unwrap();
        assert_eq!(v.len(), 3 * 16);
        assert!(
            v[..16].iter().all(|&r| (r - 1.0).abs() < 1e-6),
            "red: (1 - 0.5) / 0.5"
        );
        assert!(
            v[16..32].iter().all(|&g| (g + 2.0).abs() < 1e-6),
            "green: (0 - 0.5) / 0.25"
        );
        assert!(
            v[32..].iter().all(|&b| (b - 0.5).abs() < 1e-6),
            "blue: (1 - 0.5) / 1"
        );
    }

    #[test]
    fn an_elongated_image_beyond_the_pixel_budget_is_an_image_error() {
        let dir = tempfile::tempdir().unwrap();
        write(
            dir.path(),
            r#"{"size": {"shortest_edge": 336}, "crop_size": 336}"#,
        );
        let p = Preprocess::read(dir.path(), 336).unwrap();
        // 1x200 at shortest edge 336: 336 x 67,200 = 22.6 million pixels, over the budget.
        let err = p.pixels(&RgbImage::new(1, 200)).unwrap_err();
        assert!(matches!(err, Error::Image { .. }), "{err:?}");
        assert!(err.to_string().contains("aspect ratio"), "{err}");
        // 200x1 the other way round, and 1x60,000 (which needed a 336 x 20,160,000 image).
        for (w, h) in [(200, 1), (1, 60_000)] {
            let err = p.pixels(&RgbImage::new(w, h)).unwrap_err();
            assert!(matches!(err, Error::Image { .. }), "{w}x{h}: {err:?}");
        }
        // 1x10 is within it: 336 x 3,360 pixels.
        assert_eq!(
            p.pixels(&RgbImage::new(1, 10)).unwrap().len(),
            3 * 336 * 336
        );
    }

    #[test]
    fn bad_preprocessor_configs_are_typed_errors() {
        let dir = tempfile::tempdir().unwrap();
        let err = Preprocess::read(dir.path(), 32).unwrap_err();
        assert!(matches!(err, Error::ModelFile { .. }), "{err}");
        assert!(err.to_string().contains("missing"), "{err}");
        for (json, needle) in [
            ("{", "not JSON"),
            (
                r#"{"size": {"shortest_edge": 32}, "crop_size": 16}"#,
                "takes 32x32",
            ),
            (
                r#"{"size": {"shortest_edge": 32}, "do_center_crop": false}"#,
                "variable-size",
            ),
            (
                r#"{"size": {"shortest_edge": -3}, "crop_size": 32}"#,
                "size.shortest_edge",
            ),
            (
                r#"{"size": 32, "crop_size": 32, "image_mean": [1, 2]}"#,
                "image_mean",
            ),
            (
                r#"{"size": 32, "crop_size": 32, "image_std": [1, 0, 1]}"#,
                "zero",
            ),
            (
                r#"{"size": 32, "crop_size": 32, "do_rescale": "yes"}"#,
                "do_rescale",
            ),
        ] {
            write(dir.path(), json);
            let err = Preprocess::read(dir.path(), 32).unwrap_err();
            assert!(matches!(err, Error::ModelFile { .. }), "{json}: {err}");
            assert!(err.to_string().contains(needle), "{json}: {err}");
        }
        write(
            dir.path(),
            r#"{"size": 32, "crop_size": 32, "resample": 1}"#,
        );
        let err = Preprocess::read(dir.path(), 32).unwrap_err();
        assert!(matches!(err, Error::Unsupported { .. }), "{err}");
        write(dir.path(), r#"{"size": 32, "crop_size": 32}"#);
        let p = Preprocess::read(dir.path(), 32).unwrap();
        let err = p.pixels(&RgbImage::new(0, 3)).unwrap_err();
        assert!(matches!(err, Error::Image { .. }), "{err}");
    }
}
