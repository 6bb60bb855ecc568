//! Image resampling as PIL's `Image.resize` does it (what the Python references call: `transformers`' image
//! processors, SAM's `ResizeLongestSide`): a separable convolution, horizontal pass then vertical (Pillow's
//! order before 13.0, which runs the vertical pass first when the height shrinks much more than the width), each
//! rounding to 8 bits, with the filter's support widened by the scale when shrinking (antialiasing) and 22-bit
//! fixed-point weights. Reproducing it exactly makes preprocessed pixels bit-identical to the references'.

use image::RgbImage;

/// PIL's resampling filters that the processor may name (`resample`: 2 bilinear, 3 bicubic).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Filter {
    /// PIL's `BILINEAR` (a triangle of support 1).
    Bilinear,
    /// PIL's `BICUBIC` (Keys' cubic, a = -0.5, support 2).
    Bicubic,
}

impl Filter {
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

#[cfg(test)]
mod tests {
    use super::*;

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
