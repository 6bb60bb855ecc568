//! Planar float image operations shared by the segmenters: RGB8 → planar `[3, H, W]` floats, bilinear
//! resizing with half-pixel centres, triangle-filter resizing fused with normalisation, ImageNet normalisation.

use image::RgbImage;

/// ImageNet channel means (RGB, on the 0–1 scale).
pub(crate) const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB, on the 0–1 scale).
pub(crate) const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// `image` as planar `[3, H, W]` floats on the 0–1 scale.
pub(crate) fn planar_unit(image: &RgbImage) -> Vec<f32> {
    let plane = image.width() as usize * image.height() as usize;
    let mut out = vec![0.0f32; 3 * plane];
    for (i, px) in image.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = f32::from(px[c]) / 255.0;
        }
    }
    out
}

/// Normalises planar `[3, H, W]` values in place with ImageNet mean and std.
pub(crate) fn normalize_imagenet(planar: &mut [f32]) {
    let plane = planar.len() / 3;
    for (c, channel) in planar.chunks_mut(plane).enumerate() {
        let (mean, std) = (IMAGENET_MEAN[c], IMAGENET_STD[c]);
        for v in channel {
            *v = (*v - mean) / std;
        }
    }
}

/// Source indices and weight of each output position along one axis (half-pixel centres, edges clamped).
fn axis_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let scale = n_in as f32 / n_out as f32;
    (0..n_out)
        .map(|i| {
            let pos = ((i as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (pos.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, pos - i0 as f32)
        })
        .collect()
}

/// Resizes `channels` planes of `h × w` to `out_h × out_w` by bilinear interpolation with half-pixel centres
/// (as `F.interpolate(..., mode="bilinear", align_corners=False)` and OpenCV's `INTER_LINEAR`; no
/// antialiasing), rows first, then columns.
pub(crate) fn resize_bilinear(
    src: &[f32],
    channels: usize,
    (h, w): (usize, usize),
    (out_h, out_w): (usize, usize),
) -> Vec<f32> {
    resize_bilinear_window(src, channels, (h, w), (out_h, out_w), [0, 0, out_w, out_h])
}

/// The window `[x0, y0, x1, y1]` (output pixels, end exclusive, within `out_w × out_h`) of
/// [`resize_bilinear`]'s result, computed alone: `channels` planes of `(y1 - y0) × (x1 - x0)` with the
/// values the whole resize has there.
pub(crate) fn resize_bilinear_window(
    src: &[f32],
    channels: usize,
    (h, w): (usize, usize),
    (out_h, out_w): (usize, usize),
    [x0, y0, x1, y1]: [usize; 4],
) -> Vec<f32> {
    debug_assert_eq!(src.len(), channels * h * w);
    debug_assert!(x0 <= x1 && x1 <= out_w && y0 <= y1 && y1 <= out_h);
    let ys = &axis_taps(h, out_h)[y0..y1];
    let xs = &axis_taps(w, out_w)[x0..x1];
    let (win_h, win_w) = (ys.len(), xs.len());
    let mut rows = vec![0.0f32; win_h * w];
    let mut out = vec![0.0f32; channels * win_h * win_w];
    for c in 0..channels {
        let plane = &src[c * h * w..(c + 1) * h * w];
        for (oy, &(y0, y1, fy)) in ys.iter().enumerate() {
            let (top, bottom) = (&plane[y0 * w..(y0 + 1) * w], &plane[y1 * w..(y1 + 1) * w]);
            for (dst, (t, b)) in rows[oy * w..(oy + 1) * w]
                .iter_mut()
                .zip(top.iter().zip(bottom))
            {
                *dst = t + (b - t) * fy;
            }
        }
        let dst_plane = &mut out[c * win_h * win_w..(c + 1) * win_h * win_w];
        for oy in 0..win_h {
            let row = &rows[oy * w..(oy + 1) * w];
            let dst = &mut dst_plane[oy * win_w..(oy + 1) * win_w];
            for (d, &(x0, x1, fx)) in dst.iter_mut().zip(xs) {
                let (l, r) = (row[x0], row[x1]);
                *d = l + (r - l) * fx;
            }
        }
    }
    out
}

/// Tap range and normalised weights of each output position along one axis for a triangle (tent) filter
/// widened by the downscaling ratio: the taps and weights of `image::imageops::resize` with
/// `FilterType::Triangle`, computed the same way so that the results are bit-identical.
fn triangle_taps(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f32>)> {
    let ratio = n_in as f32 / n_out as f32;
    let sratio = ratio.max(1.0);
    let support = sratio;
    (0..n_out)
        .map(|o| {
            let centre = (o as f32 + 0.5) * ratio;
            let left = ((centre - support).floor() as i64).clamp(0, n_in as i64 - 1);
            let right = ((centre + support).ceil() as i64).clamp(left + 1, n_in as i64);
            let centre = centre - 0.5;
            let mut weights: Vec<f32> = (left..right)
                .map(|i| {
                    let x = ((i as f32 - centre) / sratio).abs();
                    if x < 1.0 { 1.0 - x } else { 0.0 }
                })
                .collect();
            let sum: f32 = weights.iter().sum();
            weights.iter_mut().for_each(|w| *w /= sum);
            (left as usize, weights)
        })
        .collect()
}

/// `image` resized to `out_h × out_w` with a triangle filter (antialiased when shrinking) and rounded to
/// 8 bits, exactly as `image::imageops::resize(image, out_w, out_h, FilterType::Triangle)` gives it, then
/// as planar `[3, out_h, out_w]` floats `(v / 255 - mean) / std`. One pass per axis over three channels
/// and a lookup table instead of the generic four-channel resampler: the same values at a fraction of the
/// time.
pub(crate) fn resize_triangle_normalized(
    image: &RgbImage,
    (out_h, out_w): (usize, usize),
    mean: [f32; 3],
    std: [f32; 3],
) -> Vec<f32> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let plane = out_h * out_w;
    let mut out = vec![0.0f32; 3 * plane];
    if w == 0 || h == 0 || plane == 0 {
        return out;
    }
    let table: Vec<[f32; 256]> = (0..3)
        .map(|c| std::array::from_fn(|v| (v as f32 / 255.0 - mean[c]) / std[c]))
        .collect();
    let src = image.as_raw();
    let mut put = |i: usize, px: [u8; 3]| {
        for c in 0..3 {
            out[c * plane + i] = table[c][usize::from(px[c])];
        }
    };
    if (w, h) == (out_w, out_h) {
        for (i, px) in src.chunks_exact(3).enumerate() {
            put(i, [px[0], px[1], px[2]]);
        }
        return out;
    }
    // Rows first (into interleaved RGB floats), then columns, as the image crate does.
    let row = 3 * w;
    let mut rows = vec![0.0f32; out_h * row];
    for ((left, weights), dst) in triangle_taps(h, out_h)
        .iter()
        .zip(rows.chunks_exact_mut(row))
    {
        for (k, &wgt) in weights.iter().enumerate() {
            let line = &src[(left + k) * row..(left + k + 1) * row];
            for (d, &v) in dst.iter_mut().zip(line) {
                *d += f32::from(v) * wgt;
            }
        }
    }
    let columns = triangle_taps(w, out_w);
    for (oy, line) in rows.chunks_exact(row).enumerate() {
        for (ox, (left, weights)) in columns.iter().enumerate() {
            let mut t = [0.0f32; 3];
            for (k, &wgt) in weights.iter().enumerate() {
                let p = &line[(left + k) * 3..(left + k) * 3 + 3];
                for c in 0..3 {
                    t[c] += p[c] * wgt;
                }
            }
            put(
                oy * out_w + ox,
                t.map(|v| v.clamp(0.0, 255.0).round() as u8),
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_size_is_a_copy() {
        let src: Vec<f32> = (0..12).map(|v| v as f32).collect();
        assert_eq!(resize_bilinear(&src, 1, (3, 4), (3, 4)), src);
    }

    #[test]
    fn upscaling_by_two_interpolates_between_centres() {
        // One row [0, 4] -> 4 columns: centres at -0.25, 0.25, 0.75, 1.25 of the source (clamped).
        let out = resize_bilinear(&[0.0, 4.0], 1, (1, 2), (1, 4));
        assert_eq!(out, vec![0.0, 1.0, 3.0, 4.0]);
    }

    #[test]
    fn downscaling_by_two_averages_pairs() {
        let out = resize_bilinear(&[0.0, 2.0, 4.0, 6.0], 1, (1, 4), (1, 2));
        assert_eq!(out, vec![1.0, 5.0]);
    }

    #[test]
    fn planes_stay_apart_and_normalisation_uses_imagenet() {
        let mut img = RgbImage::new(2, 1);
        img.put_pixel(0, 0, image::Rgb([255, 0, 0]));
        let mut planar = planar_unit(&img);
        assert_eq!(planar, vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        normalize_imagenet(&mut planar);
        assert!((planar[0] - (1.0 - 0.485) / 0.229).abs() < 1e-6);
        assert!((planar[2] - (-0.456 / 0.224)).abs() < 1e-6);
    }

    #[test]
    fn the_triangle_resize_matches_the_image_crate_bit_for_bit() {
        // Sizes that shrink by odd ratios, shrink one axis and grow the other, grow, and keep.
        let mut state = 0x2545_f491_u32;
        for (w, h, ow, oh) in [
            (640, 480, 224, 224),
            (37, 91, 14, 28),
            (10, 30, 25, 7),
            (5, 4, 12, 9),
            (8, 8, 8, 8),
        ] {
            let img = RgbImage::from_fn(w, h, |_, _| {
                let mut px = [0u8; 3];
                for p in &mut px {
                    state ^= state << 13;
                    state ^= state >> 17;
                    state ^= state << 5;
                    *p = (state >> 24) as u8;
                }
                image::Rgb(px)
            });
            let expected =
                image::imageops::resize(&img, ow, oh, image::imageops::FilterType::Triangle);
            let ours = resize_triangle_normalized(
                &img,
                (oh as usize, ow as usize),
                IMAGENET_MEAN,
                IMAGENET_STD,
            );
            let plane = (ow * oh) as usize;
            for (i, px) in expected.pixels().enumerate() {
                for c in 0..3 {
                    let want = (f32::from(px[c]) / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
                    assert_eq!(
                        ours[c * plane + i],
                        want,
                        "{w}x{h} -> {ow}x{oh}, pixel {i}, channel {c}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_window_of_the_bilinear_resize_has_the_whole_resize_values() {
        let src: Vec<f32> = (0..2 * 5 * 7).map(|v| ((v * 37) % 11) as f32).collect();
        let whole = resize_bilinear(&src, 2, (5, 7), (12, 9));
        let [x0, y0, x1, y1] = [2, 3, 8, 10];
        let win = resize_bilinear_window(&src, 2, (5, 7), (12, 9), [x0, y0, x1, y1]);
        let (ww, wh) = (x1 - x0, y1 - y0);
        assert_eq!(win.len(), 2 * ww * wh);
        for c in 0..2 {
            for y in y0..y1 {
                for x in x0..x1 {
                    assert_eq!(
                        win[c * ww * wh + (y - y0) * ww + x - x0],
                        whole[c * 108 + y * 9 + x]
                    );
                }
            }
        }
        assert!(resize_bilinear_window(&src, 2, (5, 7), (12, 9), [4, 4, 4, 9]).is_empty());
    }
}
