//! Qwen2-VL's image processor (`Qwen2VLImageProcessor`, which Qwen3-VL uses): `smart_resize` to multiples of
//! `patch_size * merge_size` within the pixel limits, PIL-exact resampling, rescale, normalize, the frame
//! repeated to fill a temporal patch, and the patches flattened in the order the vision tower reads them.

use std::path::Path;

use ambres_core::Error;
use ambres_core::pointing::SmartResize;
use image::RgbImage;
use serde_json::Value;

use super::config::VisionConfig;
use crate::folder::{FolderJson, Keys};
use crate::imageops::{Filter, PixelScale, resample};

/// One preprocessed image: `pixel_values` `[patches, channels * temporal * patch * patch]` and its grid.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Patches {
    pub(crate) values: Vec<f32>,
    /// Temporal, height and width in patches (before merging).
    pub(crate) grid: [usize; 3],
}

/// The processor's settings, checked against the vision tower's.
#[derive(Clone, Debug)]
pub(crate) struct Preprocess {
    pub(crate) resize: SmartResize,
    filter: Filter,
    scale: PixelScale,
    patch: usize,
    temporal: usize,
    merge: usize,
}

impl Preprocess {
    /// Reads `preprocessor_config.json` in `dir` (required). Absent keys take `Qwen2VLImageProcessor`'s
    /// defaults; `patch_size`, `temporal_patch_size` and `merge_size` must be the tower's.
    pub(crate) fn read(dir: &Path, vision: &VisionConfig) -> Result<Self, Error> {
        let config = FolderJson::required(dir, "preprocessor_config.json", "Qwen3-VL")?;
        let path = config.path.as_path();
        let keys = config.keys();
        if !keys.bool_or("do_resize", true)? {
            return Err(Error::unsupported(format!(
                "do_resize false ({}): the patches need sides that are multiples of patch_size * merge_size",
                path.display()
            )));
        }
        let filter = Filter::read(&keys)?;
        let patch = keys.usize_or("patch_size", 14)?;
        let temporal = keys.usize_or("temporal_patch_size", 2)?;
        let merge = keys.usize_or("merge_size", 2)?;
        if (patch, temporal, merge) != (vision.patch, vision.temporal, vision.merge) {
            return Err(Error::model_file(
                path,
                format!(
                    "patch_size {patch}, temporal_patch_size {temporal}, merge_size {merge} are not the vision \
                     tower's ({}, {}, {})",
                    vision.patch, vision.temporal, vision.merge
                ),
            ));
        }
        // `size: {shortest_edge, longest_edge}` (pixel counts, the later configs), else `min_pixels` and
        // `max_pixels` (the earlier ones).
        let size = keys.get("size").cloned().unwrap_or(Value::Null);
        let size_keys = Keys {
            path,
            prefix: "size.",
            object: &size,
        };
        let min_pixels = match size_keys.get("shortest_edge") {
            Some(_) => size_keys.usize_or("shortest_edge", 1)?,
            None => keys.usize_or("min_pixels", 56 * 56)?,
        };
        let max_pixels = match size_keys.get("longest_edge") {
            Some(_) => size_keys.usize_or("longest_edge", 1)?,
            None => keys.usize_or("max_pixels", 28 * 28 * 1280)?,
        };
        let factor = u32::try_from(patch * merge)
            .map_err(|_| Error::model_file(path, "patch_size * merge_size is too large"))?;
        let resize = SmartResize::with_factor(factor, min_pixels as u64, max_pixels as u64)
            .map_err(|e| Error::model_file(path, e.to_string()))?;
        // `Qwen2VLImageProcessor`'s mean and std default to OpenAI CLIP's; Qwen3-VL's config sets 0.5.
        let scale = PixelScale::read(&keys)?;
        Ok(Preprocess {
            resize,
            filter,
            scale,
            patch,
            temporal,
            merge,
        })
    }

    /// `image` as the tower's patches.
    ///
    /// # Errors
    /// [`Error::Image`] for an empty image; [`Error::InvalidGeometry`] for an aspect ratio above 200.
    pub(crate) fn patches(&self, image: &RgbImage) -> Result<Patches, Error> {
        if image.width() == 0 || image.height() == 0 {
            return Err(Error::image("the image is empty", None));
        }
        let (width, height) = self.resize.resized(image.width(), image.height())?;
        let resized = if (width, height) == image.dimensions() {
            image.clone()
        } else {
            resample(image, width, height, self.filter)
        };
        let (p, t, m) = (self.patch, self.temporal, self.merge);
        let (gh, gw) = (height as usize / p, width as usize / p);
        let per_patch = 3 * t * p * p;
        let mut values = vec![0.0f32; gh * gw * per_patch];
        // Rows: merge blocks row-major, then the patches inside a block row-major; columns: channel,
        // frame (the one image repeated), row and column inside the patch.
        let mut row = 0;
        for bh in 0..gh / m {
            for bw in 0..gw / m {
                for ih in 0..m {
                    for iw in 0..m {
                        let (py, px) = ((bh * m + ih) * p, (bw * m + iw) * p);
                        let out = &mut values[row * per_patch..(row + 1) * per_patch];
                        for c in 0..3 {
                            for y in 0..p {
                                for x in 0..p {
                                    let v = self.scale.value(
                                        resized.get_pixel((px + x) as u32, (py + y) as u32).0[c],
                                        c,
                                    );
                                    for frame in 0..t {
                                        out[((c * t + frame) * p + y) * p + x] = v;
                                    }
                                }
                            }
                        }
                        row += 1;
                    }
                }
            }
        }
        Ok(Patches {
            values,
            grid: [1, gh, gw],
        })
    }
}
