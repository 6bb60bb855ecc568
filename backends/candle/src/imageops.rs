//! Image resampling as PIL's `Image.resize` does it (what the Python references call: `transformers`' image
//! processors, SAM's `ResizeLongestSide`): a separable convolution, horizontal pass then vertical (Pillow's
//! order before 13.0, which runs the vertical pass first when the height shrinks much more than the width), each
//! rounding to 8 bits, with the filter's support widened by the scale when shrinking (antialiasing) and 22-bit
//! fixed-point weights. Reproducing it exactly makes preprocessed pixels bit-identical to the references'.
//!
//! Also what the `transformers` image processors' `preprocessor_config.json` says of resampling and pixel
//! values alike (`resample`; `do_rescale`, `rescale_factor`, `do_normalize`, `image_mean`, `image_std`).

use ambres_core::Error;
use image::RgbImage;
use serde_json::Value;

use crate::folder::Keys;

/// OpenAI CLIP's mean and std (`CLIPImageProcessor`'s and `Qwen2VLImageProcessor`'s defaults), written as
/// published.
#[allow(clippy::excessive_precision)]
pub(crate) const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
#[allow(clippy::excessive_precision)]
pub(crate) const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

/// PIL's resampling filters that the processor may name (`resample`: 2 bilinear, 3 bicubic).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Filter {
    /// PIL's `BILINEAR` (a triangle of support 1).
    Bilinear,
    /// PIL's `BICUBIC` (Keys' cubic, a = -0.5, support 2).
    Bicubic,
}

impl Filter {
    /// The processor's `resample` (absent: bicubic, both processors' default); another filter is an
    /// [`Error::Unsupported`].
    pub(crate) fn read(keys: &Keys<'_>) -> Result<Self, Error> {
        match keys.get("resample").map(Value::as_u64) {
            None | Some(Some(3)) => Ok(Filter::Bicubic),
            Some(Some(2)) => Ok(Filter::Bilinear),
            Some(other) => Err(Error::unsupported(format!(
                "`resample` {} ({}): bilinear (2) and bicubic (3) are supported",
                other.map_or("?".to_owned(), |n| n.to_string()),
                keys.path.display()
            ))),
        }
    }

    fn support(self) -> f64 {
        match self {
            Filter::Bilinear => 1.0,
            Filter::Bicubic => 2.0,
        }
    }

    fn weight(self, x: f64) -> f64 {
        let x = x.abs();
        match self {
            Filter::Bilinear => (1.0 - x).max(0.0),
            Filter::Bicubic => {
                const A: f64 = -0.5;
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
        }
    }
}

/// PIL's fixed-point weights for resampling `in_size` samples to `out_size`: per output sample, the first
/// input index and the weights.
fn coefficients(in_size: u32, out_size: u32, filter: Filter) -> Vec<(usize, Vec<i64>)> {
    const PRECISION: f64 = (1u64 << PRECISION_BITS) as f64;
    let scale = f64::from(in_size) / f64::from(out_size);
    let filter_scale = scale.max(1.0);
    let support = filter.support() * filter_scale;
    (0..out_size)
        .map(|xx| {
            let centre = (f64::from(xx) + 0.5) * scale;
            // C's (int) casts truncate toward zero.
            let xmin = ((centre - support + 0.5) as i64).max(0) as usize;
            let xmax = ((centre + support + 0.5) as i64).min(i64::from(in_size)) as usize;
            let weights: Vec<f64> = (xmin..xmax.max(xmin))
                .map(|x| filter.weight((x as f64 - centre + 0.5) / filter_scale))
                .collect();
            let total: f64 = weights.iter().sum();
            let fixed = weights
                .iter()
                .map(|w| {
                    let w = if total == 0.0 { *w } else { w / total };
                    if w < 0.0 {
                        (-0.5 + w * PRECISION) as i64
                    } else {
                        (0.5 + w * PRECISION) as i64
                    }
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn clip8(sum: i64) -> u8 {
    (sum >> PRECISION_BITS).clamp(0, 255) as u8
}

/// PIL's `Image.resize(size, resample)` on an RGB image (no reducing gap).
pub(crate) fn resample(image: &RgbImage, width: u32, height: u32, filter: Filter) -> RgbImage {
    let horizontal = if width != image.width() {
        let k = coefficients(image.width(), width, filter);
        let mut out = RgbImage::new(width, image.height());
        for y in 0..image.height() {
            for (xx, (xmin, weights)) in k.iter().enumerate() {
                let mut sums = [1i64 << (PRECISION_BITS - 1); 3];
                for (i, w) in weights.iter().enumerate() {
                    let p = image.get_pixel((xmin + i) as u32, y).0;
                    for c in 0..3 {
                        sums[c] += i64::from(p[c]) * w;
                    }
                }
                out.put_pixel(xx as u32, y, image::Rgb(sums.map(clip8)));
            }
        }
        out
    } else {
        image.clone()
    };
    if height == horizontal.height() {
        return horizontal;
    }
    let k = coefficients(horizontal.height(), height, filter);
    let mut out = RgbImage::new(width, height);
    for (yy, (ymin, weights)) in k.iter().enumerate() {
        for x in 0..width {
            let mut sums = [1i64 << (PRECISION_BITS - 1); 3];
            for (i, w) in weights.iter().enumerate() {
                let p = horizontal.get_pixel(x, (ymin + i) as u32).0;
                for c in 0..3 {
                    sums[c] += i64::from(p[c]) * w;
                }
            }
            out.put_pixel(x, yy as u32, image::Rgb(sums.map(clip8)));
        }
    }
    out
}

/// How a processor turns a pixel's byte into the value the vision tower gets: times `rescale_factor` (when
/// `do_rescale`), then `(v - image_mean) / image_std` for its channel (when `do_normalize`).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct PixelScale {
    rescale: Option<f64>,
    /// Mean and std per channel.
    normalize: Option<([f32; 3], [f32; 3])>,
}

impl PixelScale {
    /// Reads `do_rescale` (default true), `rescale_factor` (1/255), `do_normalize` (true), `image_mean` and
    /// `image_std` (three numbers or one; default OpenAI CLIP's). A zero in `image_std` is an
    /// [`Error::ModelFile`], as is a value of the wrong type.
    pub(crate) fn read(keys: &Keys<'_>) -> Result<Self, Error> {
        let rescale = if keys.bool_or("do_rescale", true)? {
            Some(keys.f64_or("rescale_factor", 1.0 / 255.0)?)
        } else {
            None
        };
        let normalize = if keys.bool_or("do_normalize", true)? {
            let mean = three(keys, "image_mean", CLIP_MEAN)?;
            let std = three(keys, "image_std", CLIP_STD)?;
            if std.contains(&0.0) {
                return Err(keys.bad("image_std", "free of zeros"));
            }
            Some((mean, std))
        } else {
            None
        };
        Ok(PixelScale { rescale, normalize })
    }

    /// The value of `byte` in `channel` (0 red, 1 green, 2 blue).
    pub(crate) fn value(&self, byte: u8, channel: usize) -> f32 {
        let mut v = match self.rescale {
            Some(f) => (f64::from(byte) * f) as f32,
            None => f32::from(byte),
        };
        if let Some((mean, std)) = &self.normalize {
            v = (v - mean[channel]) / std[channel];
        }
        v
    }
}

/// Three numbers (one per channel) or one for all, at `key`; `default` when absent.
fn three(keys: &Keys<'_>, key: &str, default: [f32; 3]) -> Result<[f32; 3], Error> {
    let Some(v) = keys.get(key) else {
        return Ok(default);
    };
    let bad = || keys.bad(key, "three numbers (or one)");
    match v {
        Value::Number(n) => n.as_f64().map(|x| [x as f32; 3]).ok_or_else(bad),
        Value::Array(items) if items.len() == 3 => {
            let mut out = [0.0f32; 3];
            for (o, item) in out.iter_mut().zip(items) {
                *o = item.as_f64().ok_or_else(bad)? as f32;
            }
            Ok(out)
        }
        _ => Err(bad()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn keys_of(json: &Value) -> Keys<'_> {
        Keys {
            path: Path::new("preprocessor_config.json"),
            prefix: "",
            object: json,
        }
    }

    #[test]
    fn pixel_values_are_rescaled_then_normalized_per_channel() {
        let json =
            serde_json::json!({"image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.25, 1.0]});
        let scale = PixelScale::read(&keys_of(&json)).unwrap();
        assert_eq!(scale.value(255, 0), 1.0, "(1 - 0.5) / 0.5");
        assert_eq!(scale.value(0, 1), -2.0, "(0 - 0.5) / 0.25");
        assert_eq!(scale.value(255, 2), 0.5, "(1 - 0.5) / 1");
        let json = serde_json::json!({"do_rescale": false, "do_normalize": false});
        let raw = PixelScale::read(&keys_of(&json)).unwrap();
        assert_eq!(raw.value(200, 1), 200.0);
        let json = serde_json::json!({"do_normalize": false, "rescale_factor": 0.5});
        assert_eq!(PixelScale::read(&keys_of(&json)).unwrap().value(9, 0), 4.5);
        let json = serde_json::json!({"image_mean": 0.25, "image_std": 2});
        let one = PixelScale::read(&keys_of(&json)).unwrap();
        assert_eq!(
            one.value(255, 2),
            0.375,
            "one number serves all three channels"
        );
        let defaults = PixelScale::read(&keys_of(&serde_json::json!({}))).unwrap();
        assert_eq!(defaults.value(0, 0), -CLIP_MEAN[0] / CLIP_STD[0]);
    }

    #[test]
    fn bad_pixel_settings_and_filters_are_typed_errors_naming_the_key() {
        for (json, needle) in [
            (
                serde_json::json!({"image_std": [1, 0, 1]}),
                "`image_std` must be free of zeros",
            ),
            (
                serde_json::json!({"image_std": 0}),
                "`image_std` must be free of zeros",
            ),
            (
                serde_json::json!({"image_mean": [1, 2]}),
                "`image_mean` must be three numbers",
            ),
            (
                serde_json::json!({"image_mean": ["a", 1, 2]}),
                "`image_mean` must be three numbers",
            ),
            (
                serde_json::json!({"do_rescale": "yes"}),
                "`do_rescale` must be true or false",
            ),
            (
                serde_json::json!({"rescale_factor": "x"}),
                "`rescale_factor` must be a number",
            ),
        ] {
            let err = PixelScale::read(&keys_of(&json)).unwrap_err();
            assert!(matches!(err, Error::ModelFile { .. }), "{json}: {err:?}");
            assert!(err.to_string().contains(needle), "{json}: {err}");
        }
        let no_normalize = serde_json::json!({"do_normalize": false, "image_std": 0});
        assert!(
            PixelScale::read(&keys_of(&no_normalize)).is_ok(),
            "std unused"
        );
        for (json, filter) in [
            (serde_json::json!({}), Filter::Bicubic),
            (serde_json::json!({"resample": 3}), Filter::Bicubic),
            (serde_json::json!({"resample": 2}), Filter::Bilinear),
        ] {
            assert_eq!(Filter::read(&keys_of(&json)).unwrap(), filter);
        }
        for json in [
            serde_json::json!({"resample": 1}),
            serde_json::json!({"resample": "x"}),
        ] {
            let err = Filter::read(&keys_of(&json)).unwrap_err();
            assert!(matches!(err, Error::Unsupported { .. }), "{json}: {err:?}");
        }
    }

    #[test]
    fn resampling_to_the_same_size_changes_nothing_and_constant_images_stay_constant() {
        let image = RgbImage::from_fn(7, 5, |x, y| image::Rgb([x as u8 * 30, y as u8 * 40, 9]));
        assert_eq!(resample(&image, 7, 5, Filter::Bicubic), image);
        let flat = RgbImage::from_pixel(9, 6, image::Rgb([200, 17, 0]));
        for filter in [Filter::Bilinear, Filter::Bicubic] {
            let out = resample(&flat, 4, 11, filter);
            assert_eq!((out.width(), out.height()), (4, 11));
            assert!(out.pixels().all(|p| p.0 == [200, 17, 0]), "{filter:?}");
        }
    }

    /// Bit-identical to PIL on a real case: the fixture's random 45x37 image resized by PIL's bilinear to
    /// 256x210 (SAM's `ResizeLongestSide` for a 256 input: upsampling), and by its bicubic to 38x32 (the
    /// LLaVA test's shortest-edge resize: downsampling with antialiasing) through the LLaVA pixel test.
    #[test]
    fn bilinear_matches_pil_on_the_fixture_image() {
        let (Some(input), Some(expected)) = (
            ambres_test_support::fixture("models/tiny-llava/preprocess-input.png"),
            ambres_test_support::fixture("models/tiny-llava/preprocess-expected.safetensors"),
        ) else {
            return;
        };
        let image = image::open(input).unwrap().to_rgb8();
        let ours = resample(&image, 256, 210, Filter::Bilinear);
        let reference = candle_core::safetensors::load(expected, &candle_core::Device::Cpu)
            .unwrap()["bilinear_256x210"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let ours: Vec<f32> = ours.as_raw().iter().map(|&v| f32::from(v)).collect();
        assert_eq!(ours.len(), reference.len());
        let differing = ours.iter().zip(&reference).filter(|(a, b)| a != b).count();
        assert_eq!(
            differing,
            0,
            "{differing} of {} values differ from PIL's",
            ours.len()
        );
    }
}
