//! What the vision-language models loaded from a Hugging Face folder (LLaVA, Qwen3-VL) read and set alike:
//! typed look-ups in the folder's JSON files, the builders' settings and their checks, the tokenizer with its
//! vocabulary and chat template, and the memory-mapped safetensors weights.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use ambres_core::Error;
use ambres_core::decoding::Vocabulary;
use ambres_core::model::{ChatTemplate, read_folder_json};
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use serde_json::Value;
use tokenizers::Tokenizer;

use crate::model::DEFAULT_BATCH_SIZE;

/// Typed look-ups in one JSON object, with errors that name the file and the key.
pub(crate) struct Keys<'a> {
    pub(crate) path: &'a Path,
    pub(crate) prefix: &'static str,
    pub(crate) object: &'a Value,
}

impl Keys<'_> {
    /// The [`Error::ModelFile`] saying that `key` must be `what`.
    pub(crate) fn bad(&self, key: &str, what: &str) -> Error {
        Error::model_file(self.path, format!("`{}{key}` must be {what}", self.prefix))
    }

    pub(crate) fn get(&self, key: &str) -> Option<&Value> {
        self.object.get(key).filter(|v| !v.is_null())
    }

    pub(crate) fn usize_or(&self, key: &str, default: usize) -> Result<usize, Error> {
        match self.get(key) {
            None => Ok(default),
            Some(v) => v
                .as_u64()
                .and_then(|n| usize::try_from(n).ok())
                .filter(|&n| n > 0)
                .ok_or_else(|| self.bad(key, "a positive integer")),
        }
    }

    pub(crate) fn f64_or(&self, key: &str, default: f64) -> Result<f64, Error> {
        match self.get(key) {
            None => Ok(default),
            Some(v) => v
                .as_f64()
                .filter(|x| x.is_finite())
                .ok_or_else(|| self.bad(key, "a number")),
        }
    }

    pub(crate) fn bool_or(&self, key: &str, default: bool) -> Result<bool, Error> {
        match self.get(key) {
            None => Ok(default),
            Some(v) => v.as_bool().ok_or_else(|| self.bad(key, "true or false")),
        }
    }

    pub(crate) fn str_or<'v>(&'v self, key: &str, default: &'v str) -> Result<&'v str, Error> {
        match self.get(key) {
            None => Ok(default),
            Some(v) => v.as_str().ok_or_else(|| self.bad(key, "a string")),
        }
    }

    /// One token id.
    pub(crate) fn id_or(&self, key: &str, default: u32) -> Result<u32, Error> {
        match self.get(key) {
            None => Ok(default),
            Some(v) => v
                .as_u64()
                .and_then(|n| u32::try_from(n).ok())
                .ok_or_else(|| self.bad(key, "a token id")),
        }
    }

    /// One id or a list of ids (`eos_token_id` may be either).
    pub(crate) fn ids(&self, key: &str) -> Result<Vec<u32>, Error> {
        let one = |v: &Value| v.as_u64().and_then(|n| u32::try_from(n).ok());
        match self.get(key) {
            None => Ok(Vec::new()),
            Some(Value::Array(items)) => items
                .iter()
                .map(|v| one(v).ok_or_else(|| self.bad(key, "a token id or a list of them")))
                .collect(),
            Some(v) => one(v)
                .map(|id| vec![id])
                .ok_or_else(|| self.bad(key, "a token id or a list of them")),
        }
    }
}

/// One JSON file of a model folder, kept with its path for errors.
#[derive(Debug)]
pub(crate) struct FolderJson {
    pub(crate) path: PathBuf,
    pub(crate) json: Value,
}

impl FolderJson {
    /// `name` in `dir`, which a `kind` folder (e.g. `llava-hf`) must have: an [`Error::ModelFile`] when it is
    /// missing or not JSON.
    pub(crate) fn required(dir: &Path, name: &str, kind: &str) -> Result<Self, Error> {
        let path = dir.join(name);
        match read_folder_json(dir, name)? {
            Some(json) => Ok(FolderJson { path, json }),
            None => Err(Error::model_file(
                &path,
                format!("missing: a {kind} folder has {name}"),
            )),
        }
    }

    /// The file's top-level keys.
    pub(crate) fn keys(&self) -> Keys<'_> {
        Keys {
            path: &self.path,
            prefix: "",
            object: &self.json,
        }
    }

    /// The keys of the object at `key` (required), reported as `prefix` + key.
    pub(crate) fn section(&self, key: &str, prefix: &'static str) -> Result<Keys<'_>, Error> {
        self.json
            .get(key)
            .filter(|v| v.is_object())
            .map(|object| Keys {
                path: &self.path,
                prefix,
                object,
            })
            .ok_or_else(|| {
                Error::model_file(&self.path, format!("missing key `{key}` (an object)"))
            })
    }

    /// Refuses a `model_type` other than `expected` with [`Error::Unsupported`]: the `loader` (e.g.
    /// `LLaVA`) reads `expected` (`what`, e.g. `LLaVA-1.5, llava-hf`).
    pub(crate) fn require_model_type(
        &self,
        expected: &str,
        loader: &str,
        what: &str,
    ) -> Result<(), Error> {
        let model_type = self.keys().str_or("model_type", "")?.to_owned();
        if model_type != expected {
            return Err(Error::unsupported(format!(
                "model_type `{model_type}` ({}): the candle {loader} loader reads `{expected}` ({what})",
                self.path.display()
            )));
        }
        Ok(())
    }
}

/// The end-of-sequence ids: `eos_token_id` of `text` (the config's `text_config`), then those of the
/// optional `generation_config.json` in `dir` not listed yet.
pub(crate) fn eos_ids(dir: &Path, text: &Keys<'_>) -> Result<Vec<u32>, Error> {
    let mut eos = text.ids("eos_token_id")?;
    if let Some(generation) = read_folder_json(dir, "generation_config.json")? {
        let path = dir.join("generation_config.json");
        let g = Keys {
            path: &path,
            prefix: "",
            object: &generation,
        };
        for id in g.ids("eos_token_id")? {
            if !eos.contains(&id) {
                eos.push(id);
            }
        }
    }
    Ok(eos)
}

/// The settings of a folder model's builder, with their defaults ([`folder_builder_setters`] writes them).
#[derive(Clone, Debug)]
pub(crate) struct FolderSettings {
    pub(crate) dir: PathBuf,
    pub(crate) chat_template: Option<String>,
    pub(crate) context_size: Option<usize>,
    pub(crate) batch_size: usize,
    pub(crate) reuse_kv_cache: bool,
    pub(crate) image_cache: usize,
    pub(crate) device: Device,
}

impl FolderSettings {
    /// The defaults for the folder `dir`, keeping `image_cache` images' encodings.
    pub(crate) fn new(dir: PathBuf, image_cache: usize) -> Self {
        FolderSettings {
            dir,
            chat_template: None,
            context_size: None,
            batch_size: DEFAULT_BATCH_SIZE,
            reuse_kv_cache: true,
            image_cache,
            device: Device::Cpu,
        }
    }

    /// Refuses a batch size of 0 and a context size below 2 ([`Error::Config`]) and a folder that is not one
    /// ([`Error::ModelFile`]), before anything is read.
    pub(crate) fn check(&self) -> Result<(), Error> {
        if self.batch_size == 0 {
            return Err(Error::config("batch_size must be at least 1"));
        }
        if self.context_size.is_some_and(|n| n < 2) {
            return Err(Error::config("context_size must be at least 2"));
        }
        if !self.dir.is_dir() {
            return Err(Error::model_file(&self.dir, "not a folder"));
        }
        Ok(())
    }

    /// The context size: the setting, capped by (and by default) the model's `max_positions`.
    pub(crate) fn context_size(&self, max_positions: usize) -> usize {
        self.context_size
            .unwrap_or(max_positions)
            .min(max_positions)
    }

    /// `candle:{family}{folder name}` (`fallback` for a folder without a name).
    pub(crate) fn model_name(&self, family: &str, fallback: &str) -> String {
        let folder = self
            .dir
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| fallback.to_owned());
        format!("candle:{family}{folder}")
    }
}

/// The `with_*` setters of a folder model's builder (a struct with a `settings: FolderSettings` field):
/// chat template, context size (`$positions` says what an image takes), batch size, KV-cache reuse, image
/// cache (`$cached` says what it keeps, `$default_cache` names its default) and device.
macro_rules! folder_builder_setters {
    (positions: $positions:literal, cached: $cached:literal, default_cache: $default_cache:literal) => {
        /// Overrides the chat template (Jinja text). Default: the folder's (`chat_template.jinja`,
        /// `chat_template.json` or `tokenizer_config.json`).
        pub fn with_chat_template(mut self, template: impl Into<String>) -> Self {
            self.settings.chat_template = Some(template.into());
            self
        }

        #[doc = concat!(
            "The most positions a prompt (", $positions, ") plus its reply may take.\n",
            "Default and cap: `text_config.max_position_embeddings`."
        )]
        pub fn with_context_size(mut self, positions: usize) -> Self {
            self.settings.context_size = Some(positions);
            self
        }

        /// Positions per forward pass while evaluating a prompt. Default [`crate::DEFAULT_BATCH_SIZE`].
        pub fn with_batch_size(mut self, positions: usize) -> Self {
            self.settings.batch_size = positions;
            self
        }

        /// Whether a new session continues from a sequence an earlier one evaluated when that sequence is
        /// a prefix of its prompt (tokens and image ids). Default `true`.
        pub fn with_reuse_kv_cache(mut self, reuse: bool) -> Self {
            self.settings.reuse_kv_cache = reuse;
            self
        }

        #[doc = concat!(
            "How many images' ", $cached, " are kept, by `Observation::id` (0: encode every time).\n",
            "Default [`", $default_cache, "`]."
        )]
        pub fn with_image_cache(mut self, images: usize) -> Self {
            self.settings.image_cache = images;
            self
        }

        /// The device to run on. Default the CPU.
        pub fn with_device(mut self, device: Device) -> Self {
            self.settings.device = device;
            self
        }
    };
}
pub(crate) use folder_builder_setters;

/// The text of a special token in `tokenizer_config.json` (a string or an `{content}` object).
fn special_token_text(tokenizer_config: &Value, key: &str) -> Option<String> {
    match tokenizer_config.get(key)? {
        Value::String(s) => Some(s.clone()),
        Value::Object(o) => o.get("content").and_then(Value::as_str).map(str::to_owned),
        _ => None,
    }
}

/// A folder's tokenizer (`tokenizer.json`), the vocabulary built from it and the chat template, with the
/// special tokens of `tokenizer_config.json`.
pub(crate) struct FolderTokenizer {
    pub(crate) tokenizer: Tokenizer,
    pub(crate) vocabulary: Vocabulary,
    pub(crate) template: ChatTemplate,
    /// The id of `bos_token`, when the tokenizer has it.
    pub(crate) bos: Option<u32>,
    path: PathBuf,
}

impl FolderTokenizer {
    /// Reads the tokenizer of `settings`' folder. The end-of-sequence ids are `eos` (the config's) and
    /// `eos_token`'s; the template is the override of `settings`, else the folder's (`builder` names the
    /// builder whose `with_chat_template` sets one, in the error for a folder without).
    ///
    /// # Errors
    /// [`Error::ModelFile`] for a missing or unreadable `tokenizer.json` or a `tokenizer_config.json` that is
    /// not JSON; [`Error::Vocabulary`] for a tokenizer without an end-of-sequence token; [`Error::Config`]
    /// for no template or one that does not compile.
    pub(crate) fn read(
        settings: &FolderSettings,
        eos: &[u32],
        builder: &str,
    ) -> Result<Self, Error> {
        let dir = &settings.dir;
        let path = dir.join("tokenizer.json");
        let json = std::fs::read(&path)
            .map_err(|e| Error::model_file(&path, format!("cannot read the tokenizer: {e}")))?;
        let tokenizer = Tokenizer::from_bytes(&json).map_err(|e| {
            Error::model_file(&path, format!("the tokenizers crate cannot read it: {e}"))
        })?;
        let tokenizer_config = read_folder_json(dir, "tokenizer_config.json")?.unwrap_or_default();
        let token_text = |key: &str| special_token_text(&tokenizer_config, key);
        let mut eos = eos.to_vec();
        if let Some(id) = token_text("eos_token").and_then(|t| tokenizer.token_to_id(&t))
            && !eos.contains(&id)
        {
            eos.push(id);
        }
        let vocabulary = Vocabulary::from_tokenizer_json(&json)?;
        let vocabulary = if eos.is_empty() {
            vocabulary
        } else {
            vocabulary.with_eos(eos)?
        };
        let (source, origin) = match &settings.chat_template {
            Some(text) => (text.clone(), "override".to_owned()),
            None => ChatTemplate::source_in_folder(dir)?.ok_or_else(|| {
                Error::config(format!(
                    "{} has no chat template (no chat_template.jinja, chat_template.json or `chat_template` in \
                     tokenizer_config.json); set one with {builder}::with_chat_template",
                    dir.display()
                ))
            })?,
        };
        let template = ChatTemplate::new(
            &source,
            &token_text("bos_token").unwrap_or_default(),
            &token_text("eos_token").unwrap_or_default(),
            origin,
        )?;
        let bos = token_text("bos_token").and_then(|t| tokenizer.token_to_id(&t));
        Ok(FolderTokenizer {
            tokenizer,
            vocabulary,
            template,
            bos,
            path,
        })
    }

    /// The text of token `id`, which `config.json` gives as `what`: an [`Error::ModelFile`] when the
    /// tokenizer does not have it.
    pub(crate) fn token_text(&self, id: u32, what: &str) -> Result<String, Error> {
        self.tokenizer.id_to_token(id).ok_or_else(|| {
            Error::model_file(
                &self.path,
                format!("the {what} {id} (config.json) is not in the tokenizer"),
            )
        })
    }
}

/// A folder's safetensors weights, memory-mapped, with every tensor's shape for the checks before loading.
pub(crate) struct Weights {
    stored: MmapedSafetensors,
    files: Vec<PathBuf>,
    pub(crate) shapes: HashMap<String, Vec<usize>>,
}

impl Weights {
    /// Maps the safetensors files of `dir` ([`weight_files`]).
    pub(crate) fn map(dir: &Path) -> Result<Self, Error> {
        let files = weight_files(dir)?;
        // SAFETY: the files are memory-mapped read-only; like every safetensors loader, this relies on no
        // one changing them while the model is loaded.
        let stored = unsafe { MmapedSafetensors::multi(&files) }.map_err(|e| {
            Error::model_file(&files[0], format!("not a readable safetensors file: {e}"))
        })?;
        let shapes = stored
            .tensors()
            .into_iter()
            .map(|(name, view)| (name, view.shape().to_vec()))
            .collect();
        Ok(Weights {
            stored,
            files,
            shapes,
        })
    }

    /// Checks that every `(name, shape)` of `expected` (what the config implies) is stored with that shape:
    /// candle's loaders would otherwise fail deep inside, or panic. An [`Error::ModelFile`] names the first
    /// missing tensor or wrong shape.
    pub(crate) fn check_shapes(
        &self,
        expected: impl IntoIterator<Item = (String, Vec<usize>)>,
    ) -> Result<(), Error> {
        for (name, shape) in expected {
            match self.shapes.get(&name) {
                None => {
                    return Err(Error::model_file(
                        self.origin(),
                        format!("missing tensor `{name}` (config.json implies it)"),
                    ));
                }
                Some(have) if *have != shape => {
                    return Err(Error::model_file(
                        self.origin(),
                        format!(
                            "tensor `{name}` has shape {have:?}, but config.json implies {shape:?}"
                        ),
                    ));
                }
                Some(_) => {}
            }
        }
        Ok(())
    }

    /// The file named in errors about the weights (the first one).
    pub(crate) fn origin(&self) -> &Path {
        &self.files[0]
    }

    /// The weights as F32 tensors on `device`, and the file named in load errors.
    pub(crate) fn into_var_builder(self, device: &Device) -> (VarBuilder<'static>, PathBuf) {
        let origin = self.files[0].clone();
        let vb = VarBuilder::from_backend(Box::new(self.stored), DType::F32, device.clone());
        (vb, origin)
    }
}

/// The [`Error::ModelFile`] of candle failing to load the weights of `origin`.
pub(crate) fn load_error(origin: &Path) -> impl Fn(candle_core::Error) -> Error + '_ {
    move |e| Error::model_file(origin, format!("candle could not load the weights: {e}"))
}

/// The safetensors files of a folder (never empty): the shards listed by `model.safetensors.index.json`,
/// else `model.safetensors`. An index that lists no shards is an [`Error::ModelFile`].
pub(crate) fn weight_files(dir: &Path) -> Result<Vec<PathBuf>, Error> {
    let index_path = dir.join("model.safetensors.index.json");
    if let Some(index) = read_folder_json(dir, "model.safetensors.index.json")? {
        let map = index
            .get("weight_map")
            .and_then(Value::as_object)
            .ok_or_else(|| {
                Error::model_file(&index_path, "missing key `weight_map` (an object)")
            })?;
        let mut files: Vec<PathBuf> = Vec::new();
        for file in map.values() {
            let name = file.as_str().ok_or_else(|| {
                Error::model_file(&index_path, "`weight_map` values must be file names")
            })?;
            let path = dir.join(name);
            if !files.contains(&path) {
                files.push(path);
            }
        }
        if files.is_empty() {
            return Err(Error::model_file(
                &index_path,
                "`weight_map` lists no shards (an empty object)",
            ));
        }
        for path in &files {
            if !path.is_file() {
                return Err(Error::model_file(
                    path,
                    "missing: model.safetensors.index.json lists it",
                ));
            }
        }
        return Ok(files);
    }
    let single = dir.join("model.safetensors");
    if !single.is_file() {
        return Err(Error::model_file(
            &single,
            "missing: no model.safetensors or model.safetensors.index.json in the folder",
        ));
    }
    Ok(vec![single])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_index_that_lists_no_shards_is_a_model_file_error() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("model.safetensors.index.json"),
            r#"{"weight_map": {}}"#,
        )
        .unwrap();
        let err = weight_files(dir.path()).unwrap_err();
        assert!(matches!(err, Error::ModelFile { .. }), "{err:?}");
        assert!(err.to_string().contains("lists no shards"), "{err}");
    }

    #[test]
    fn weights_name_a_missing_tensor_and_a_wrong_shape() {
        let dir = tempfile::tempdir().unwrap();
        let a = candle_core::Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap();
        candle_core::safetensors::save(
            &HashMap::from([("a".to_owned(), a)]),
            dir.path().join("model.safetensors"),
        )
        .unwrap();
        let weights = Weights::map(dir.path()).unwrap();
        assert!(weights.check_shapes([("a".to_owned(), vec![2, 3])]).is_ok());
        for (expected, needle) in [
            (
                ("a".to_owned(), vec![3, 2]),
                "tensor `a` has shape [2, 3], but config.json implies [3, 2]",
            ),
            (
                ("b".to_owned(), vec![1]),
                "missing tensor `b` (config.json implies it)",
            ),
        ] {
            let err = weights.check_shapes([expected]).unwrap_err();
            assert!(matches!(err, Error::ModelFile { .. }), "{err:?}");
            assert!(err.to_string().contains(needle), "{err}");
        }
    }

    fn file(dir: &Path, name: &str, json: &str) {
        std::fs::write(dir.join(name), json).unwrap();
    }

    #[test]
    fn a_folder_json_names_the_file_and_key_it_refuses() {
        let dir = tempfile::tempdir().unwrap();
        let err = FolderJson::required(dir.path(), "config.json", "Qwen3-VL").unwrap_err();
        assert!(
            err.to_string()
                .contains("missing: a Qwen3-VL folder has config.json"),
            "{err}"
        );
        file(
            dir.path(),
            "config.json",
            r#"{"model_type": "llava", "text_config": 3, "image_token_id": -1}"#,
        );
        let config = FolderJson::required(dir.path(), "config.json", "Qwen3-VL").unwrap();
        assert!(config.require_model_type("llava", "LLaVA", "x").is_ok());
        let err = config
            .require_model_type("qwen3_vl", "Qwen-VL", "Qwen3-VL dense")
            .unwrap_err();
        assert!(matches!(err, Error::Unsupported { .. }), "{err:?}");
        assert!(
            err.to_string()
                .contains("the candle Qwen-VL loader reads `qwen3_vl` (Qwen3-VL dense)"),
            "{err}"
        );
        let err = config.section("text_config", "text_config.").err().unwrap();
        assert!(
            err.to_string()
                .contains("missing key `text_config` (an object)"),
            "{err}"
        );
        let err = config.keys().id_or("image_token_id", 7).unwrap_err();
        assert!(
            err.to_string()
                .contains("`image_token_id` must be a token id"),
            "{err}"
        );
        assert_eq!(config.keys().id_or("vision_end_token_id", 7).unwrap(), 7);
    }

    #[test]
    fn eos_ids_add_the_generation_configs_after_the_configs() {
        let dir = tempfile::tempdir().unwrap();
        let text = serde_json::json!({"eos_token_id": [2, 5]});
        let keys = Keys {
            path: Path::new("config.json"),
            prefix: "text_config.",
            object: &text,
        };
        assert_eq!(eos_ids(dir.path(), &keys).unwrap(), [2, 5]);
        file(
            dir.path(),
            "generation_config.json",
            r#"{"eos_token_id": [5, 9]}"#,
        );
        assert_eq!(eos_ids(dir.path(), &keys).unwrap(), [2, 5, 9]);
        file(
            dir.path(),
            "generation_config.json",
            r#"{"eos_token_id": "x"}"#,
        );
        let err = eos_ids(dir.path(), &keys).unwrap_err();
        assert!(matches!(err, Error::ModelFile { .. }), "{err:?}");
    }

    #[test]
    fn folder_settings_are_checked_before_anything_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let settings = FolderSettings::new(dir.path().to_owned(), 4);
        assert!(settings.check().is_ok());
        assert_eq!(settings.context_size(512), 512);
        let config = |s: FolderSettings| match s.check() {
            Err(Error::Config { reason, .. }) => reason,
            other => panic!("expected Error::Config, got {other:?}"),
        };
        let mut zero = settings.clone();
        zero.batch_size = 0;
        assert_eq!(config(zero), "batch_size must be at least 1");
        let mut one = settings.clone();
        one.context_size = Some(1);
        assert_eq!(config(one), "context_size must be at least 2");
        let mut large = settings.clone();
        large.context_size = Some(4096);
        assert_eq!(large.context_size(512), 512, "capped by the model");
        let absent = FolderSettings::new(dir.path().join("absent"), 4);
        assert!(matches!(absent.check(), Err(Error::ModelFile { .. })));
        assert_eq!(
            absent.model_name("qwen3-vl:", "model"),
            "candle:qwen3-vl:absent"
        );
    }
}
