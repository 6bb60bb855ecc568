//! The JSON files of a model folder in the ONNX export layout: `config.json`, `tokenizer_config.json`,
//! `preprocessor_config.json`, and where the graphs are.

use std::path::{Path, PathBuf};

use ambres_core::Error;
use ambres_core::model::read_folder_json;
use serde_json::Value;

/// The graph `name` of `dir`: `dir/onnx/NAME` (the transformers.js layout), else `dir/NAME`.
pub(crate) fn graph_path(dir: &Path, name: &str) -> Option<PathBuf> {
    [dir.join("onnx").join(name), dir.join(name)]
        .into_iter()
        .find(|p| p.is_file())
}

/// `key` of `config`, or of its `text_config` (multimodal configs nest the language model's settings).
fn lookup<'a>(config: &'a Value, key: &str) -> Option<&'a Value> {
    config
        .get(key)
        .or_else(|| config.get("text_config").and_then(|t| t.get(key)))
}

/// What `config.json` (and `generation_config.json`) say that this backend uses.
#[derive(Debug, Default)]
pub(crate) struct ModelConfig {
    /// The token that stands for an image in a prompt (`image_token_id`, or LLaVA's `image_token_index`).
    pub(crate) image_token: Option<u32>,
    /// End-of-sequence ids (`eos_token_id`: one or a list).
    pub(crate) eos: Vec<u32>,
    /// The most positions the model can take (`max_position_embeddings`).
    pub(crate) max_positions: Option<usize>,
}

fn ids(value: Option<&Value>) -> Vec<u32> {
    match value {
        Some(Value::Number(n)) => n.as_u64().map(|n| n as u32).into_iter().collect(),
        Some(Value::Array(items)) => items
            .iter()
            .filter_map(|v| v.as_u64().map(|n| n as u32))
            .collect(),
        _ => Vec::new(),
    }
}

impl ModelConfig {
    pub(crate) fn read(dir: &Path) -> Result<ModelConfig, Error> {
        let config = read_folder_json(dir, "config.json")?.unwrap_or(Value::Null);
        let generation = read_folder_json(dir, "generation_config.json")?.unwrap_or(Value::Null);
        let image_token = ["image_token_id", "image_token_index"]
            .iter()
            .find_map(|k| lookup(&config, k).and_then(Value::as_u64))
            .map(|n| n as u32);
        let mut eos = ids(lookup(&config, "eos_token_id"));
        for id in ids(generation.get("eos_token_id")) {
            if !eos.contains(&id) {
                eos.push(id);
            }
        }
        let max_positions = lookup(&config, "max_position_embeddings")
            .and_then(Value::as_u64)
            .map(|n| n as usize);
        Ok(ModelConfig {
            image_token,
            eos,
            max_positions,
        })
    }
}

/// A special token's text from `tokenizer_config.json` (`"<eos>"` or `{"content": "<eos>"}`).
pub(crate) fn special_token_text(tokenizer_config: &Value, key: &str) -> Option<String> {
    match tokenizer_config.get(key)? {
        Value::String(s) => Some(s.clone()),
        Value::Object(o) => o.get("content").and_then(Value::as_str).map(str::to_owned),
        _ => None,
    }
}

/// How an image becomes `pixel_values`, from `preprocessor_config.json`.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Preprocess {
    /// Height and width the image is resized to.
    pub(crate) size: (usize, usize),
    /// Multiplies each 0–255 value (`rescale_factor`, default 1/255; 1 when `do_rescale` is false).
    pub(crate) rescale: f32,
    /// Per-channel mean and std subtracted and divided after rescaling (none when `do_normalize` is false).
    pub(crate) normalize: Option<([f32; 3], [f32; 3])>,
}

fn three(path: &Path, value: Option<&Value>, key: &str) -> Result<[f32; 3], Error> {
    let list: Vec<f32> = match value {
        Some(Value::Array(items)) => items
            .iter()
            .filter_map(|v| v.as_f64().map(|f| f as f32))
            .collect(),
        Some(Value::Number(n)) => n.as_f64().map(|f| vec![f as f32; 3]).unwrap_or_default(),
        _ => Vec::new(),
    };
    <[f32; 3]>::try_from(list.as_slice()).map_err(|_| {
        Error::model_file(
            path,
            format!("`{key}` must be three numbers (one per RGB channel)"),
        )
    })
}

impl Preprocess {
    /// Reads `preprocessor_config.json`: `size` as `{height, width}`, `{shortest_edge}` or a number (both
    /// give a square), `do_rescale` / `rescale_factor`, `do_normalize` / `image_mean` / `image_std`.
    /// `graph_size` is the vision encoder's fixed input size, used when the file gives none.
    pub(crate) fn read(
        dir: &Path,
        graph_size: Option<(usize, usize)>,
    ) -> Result<Preprocess, Error> {
        let path = dir.join("preprocessor_config.json");
        let config = read_folder_json(dir, "preprocessor_config.json")?.ok_or_else(|| {
            Error::model_file(
                &path,
                "missing: the vision encoder needs its preprocessor config (image size, mean, std)",
            )
        })?;
        let side = |v: &Value| v.as_u64().map(|n| n as usize);
        let size = match config.get("size") {
            Some(Value::Object(o)) => {
                match (o.get("height"), o.get("width"), o.get("shortest_edge")) {
                    (Some(h), Some(w), _) => side(h).zip(side(w)),
                    (_, _, Some(s)) => side(s).map(|s| (s, s)),
                    _ => None,
                }
            }
            Some(v) => side(v).map(|s| (s, s)),
            None => None,
        }
        .or(graph_size)
        .filter(|&(h, w)| h > 0 && w > 0)
        .ok_or_else(|| {
            Error::model_file(
                &path,
                "no image size: `size` must be {height, width}, {shortest_edge} or a number",
            )
        })?;
        let flag = |key: &str| config.get(key).and_then(Value::as_bool).unwrap_or(true);
        let rescale = if flag("do_rescale") {
            config
                .get("rescale_factor")
                .and_then(Value::as_f64)
                .unwrap_or(1.0 / 255.0) as f32
        } else {
            1.0
        };
        let normalize = if flag("do_normalize") {
            let mean = three(&path, config.get("image_mean"), "image_mean")?;
            let std = three(&path, config.get("image_std"), "image_std")?;
            if std.contains(&0.0) {
                return Err(Error::model_file(&path, "`image_std` has a zero"));
            }
            Some((mean, std))
        } else {
            None
        };
        Ok(Preprocess {
            size,
            rescale,
            normalize,
        })
    }

    /// `image` as `pixel_values` `[3, H, W]`: resized (bilinear, half-pixel centres) when its size differs,
    /// rescaled, normalised.
    pub(crate) fn pixels(&self, image: &image::RgbImage) -> Vec<f32> {
        let (w, h) = (image.width() as usize, image.height() as usize);
        let plane = w * h;
        let mut planar = vec![0.0f32; 3 * plane];
        for (i, px) in image.pixels().enumerate() {
            for c in 0..3 {
                planar[c * plane + i] = f32::from(px[c]);
            }
        }
        let (out_h, out_w) = self.size;
        if (h, w) != (out_h, out_w) {
            planar = crate::imageops::resize_bilinear(&planar, 3, (h, w), (out_h, out_w));
        }
        let plane = out_h * out_w;
        for (c, channel) in planar.chunks_mut(plane).enumerate() {
            for v in channel {
                let x = *v * self.rescale;
                *v = match self.normalize {
                    Some((mean, std)) => (x - mean[c]) / std[c],
                    None => x,
                };
            }
        }
        planar
    }
}

/// `tokenizer.json` changed so that it tokenizes text as the continuation of a reply rather than as the
/// start of a text: the `Prepend` normalizer that SentencePiece-style tokenizers use to put `▁` before the
/// first word is dropped, a `Metaspace` pre-tokenizer prepends never, a `ByteLevel` one adds no prefix
/// space. `None` when nothing needs changing (or the file is not a JSON object).
pub(crate) fn continuation_tokenizer_json(json: &[u8]) -> Option<Vec<u8>> {
    fn strip(value: &mut Value) {
        match value.get("type").and_then(Value::as_str) {
            Some("Sequence") => {
                for key in ["normalizers", "pretokenizers"] {
                    if let Some(Value::Array(items)) = value.get_mut(key) {
                        items.retain(|n| n.get("type").and_then(Value::as_str) != Some("Prepend"));
                        items.iter_mut().for_each(strip);
                    }
                }
            }
            Some("Prepend") => *value = Value::Null,
            Some("Metaspace") => {
                value["prepend_scheme"] = Value::from("never");
                if value.get("add_prefix_space").is_some() {
                    value["add_prefix_space"] = Value::from(false);
                }
            }
            Some("ByteLevel") => value["add_prefix_space"] = Value::from(false),
            _ => {}
        }
    }
    let mut spec: Value = serde_json::from_slice(json).ok()?;
    let object = spec.as_object_mut()?;
    let mut changed = false;
    for key in ["normalizer", "pre_tokenizer"] {
        if let Some(part) = object.get_mut(key) {
            let before = part.clone();
            strip(part);
            changed |= *part != before;
        }
    }
    if changed {
        serde_json::to_vec(&spec).ok()
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn folder(files: &[(&str, &str)]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for (name, text) in files {
            std::fs::write(dir.path().join(name), text).unwrap();
        }
        dir
    }

    #[test]
    fn config_reads_nested_and_listed_ids() {
        let dir = folder(&[
            (
                "config.json",
                r#"{"image_token_index": 32000, "text_config": {"eos_token_id": 2, "max_position_embeddings": 4096}}"#,
            ),
            ("generation_config.json", r#"{"eos_token_id": [2, 7]}"#),
        ]);
        let config = ModelConfig::read(dir.path()).unwrap();
        assert_eq!(config.image_token, Some(32000));
        assert_eq!(config.eos, vec![2, 7]);
        assert_eq!(config.max_positions, Some(4096));
        let empty = folder(&[]);
        assert_eq!(
            ModelConfig::read(empty.path()).unwrap().eos,
            Vec::<u32>::new()
        );
        let bad = folder(&[("config.json", "{")]);
        assert!(matches!(
            ModelConfig::read(bad.path()),
            Err(Error::ModelFile { .. })
        ));
    }

    #[test]
    fn preprocessor_sizes_and_errors() {
        let read = |text: &str| {
            let dir = folder(&[("preprocessor_config.json", text)]);
            Preprocess::read(dir.path(), None)
        };
        let p = read(
            r#"{"size": {"shortest_edge": 336}, "image_mean": 0.5, "image_std": [0.5, 0.5, 0.5]}"#,
        )
        .unwrap();
        assert_eq!((p.size, p.rescale), ((336, 336), 1.0 / 255.0));
        let p = read(
            r#"{"size": {"height": 2, "width": 3}, "do_rescale": false, "do_normalize": false}"#,
        )
        .unwrap();
        assert_eq!((p.size, p.rescale, p.normalize), ((2, 3), 1.0, None));
        for bad in [
            r#"{"image_mean": [0.5], "image_std": [0.5, 0.5, 0.5], "size": 4}"#,
            r#"{"image_mean": 0.5, "image_std": 0.0, "size": 4}"#,
            r#"{"do_normalize": false}"#,
        ] {
            assert!(matches!(read(bad), Err(Error::ModelFile { .. })), "{bad}");
        }
        let none = folder(&[]);
        assert!(matches!(
            Preprocess::read(none.path(), Some((4, 4))),
            Err(Error::ModelFile { .. })
        ));
    }

    #[test]
    fn pixels_are_rescaled_normalised_and_resized() {
        let p = Preprocess {
            size: (2, 2),
            rescale: 1.0 / 255.0,
            normalize: Some(([0.5; 3], [0.5; 3])),
        };
        let image = image::RgbImage::from_pixel(2, 2, image::Rgb([255, 0, 51]));
        let px = p.pixels(&image);
        assert_eq!(px.len(), 12);
        assert_eq!(&px[..4], &[1.0; 4]);
        assert_eq!(&px[4..8], &[-1.0; 4]);
        assert!((px[8] - (0.2 - 0.5) / 0.5).abs() < 1e-6);
        let big = image::RgbImage::from_pixel(8, 6, image::Rgb([255, 0, 51]));
        assert_eq!(p.pixels(&big), px);
        // Per-channel mean and std that differ from each other: subtract the mean, then divide by the std.
        let p = Preprocess {
            size: (1, 1),
            rescale: 1.0 / 255.0,
            normalize: Some(([0.1, 0.2, 0.3], [0.5, 0.25, 0.125])),
        };
        let px = p.pixels(&image::RgbImage::from_pixel(1, 1, image::Rgb([255, 0, 51])));
        let want = [(1.0 - 0.1) / 0.5, (0.0 - 0.2) / 0.25, (0.2 - 0.3) / 0.125];
        for (c, (got, want)) in px.iter().zip(want).enumerate() {
            assert!(
                (got - want).abs() < 1e-5,
                "channel {c}: {got} against {want}"
            );
        }
    }

    #[test]
    fn the_continuation_tokenizer_prepends_nothing() {
        let spm = br#"{"normalizer": {"type": "Sequence", "normalizers": [{"type": "Prepend", "prepend": "\u2581"}, {"type": "Replace", "pattern": {"String": " "}, "content": "\u2581"}]}, "pre_tokenizer": null, "model": {}}"#;
        let out: Value =
            serde_json::from_slice(&continuation_tokenizer_json(spm).unwrap()).unwrap();
        assert_eq!(
            out["normalizer"]["normalizers"],
            serde_json::json!([{"type": "Replace", "pattern": {"String": " "}, "content": "\u{2581}"}])
        );
        let meta = br#"{"normalizer": null, "pre_tokenizer": {"type": "Metaspace", "replacement": "\u2581", "prepend_scheme": "first", "split": false}}"#;
        let out: Value =
            serde_json::from_slice(&continuation_tokenizer_json(meta).unwrap()).unwrap();
        assert_eq!(out["pre_tokenizer"]["prepend_scheme"], "never");
        let byte_level = br#"{"pre_tokenizer": {"type": "Sequence", "pretokenizers": [{"type": "ByteLevel", "add_prefix_space": true}]}}"#;
        let out: Value =
            serde_json::from_slice(&continuation_tokenizer_json(byte_level).unwrap()).unwrap();
        assert_eq!(
            out["pre_tokenizer"]["pretokenizers"][0]["add_prefix_space"],
            false
        );
        // Nothing to change, or not a tokenizer: the tokenizer is used as it is.
        let plain = br#"{"normalizer": null, "pre_tokenizer": {"type": "ByteLevel", "add_prefix_space": false}}"#;
        assert_eq!(continuation_tokenizer_json(plain), None);
        assert_eq!(continuation_tokenizer_json(b"[1, 2]"), None);
        assert_eq!(continuation_tokenizer_json(b"not json"), None);
    }
}
