//! Chat templates the Hugging Face way: the model's Jinja `chat_template` rendered with `minijinja`
//! (feature `chat-template`), for the local backends that tokenize a rendered prompt themselves (candle, ort).
//!
//! The template comes from the backend: GGUF metadata (`tokenizer.chat_template`), a model folder
//! ([`ChatTemplate::source_in_folder`]: `chat_template.jinja`, `chat_template.json` or
//! `tokenizer_config.json`), or a builder's override. Rendering follows
//! `transformers`' `apply_chat_template`: `trim_blocks` and `lstrip_blocks` on, the variables `messages`
//! (each `{role, content}`), `add_generation_prompt` (always true: the prompt ends with the opening of the
//! assistant's turn), `bos_token` and `eos_token`, the function `raise_exception`, and Python string methods
//! (`.strip()`, `.startswith()`, …) through `minijinja-contrib`'s pycompat.

use std::path::Path;

use crate::error::Error;
use crate::model::{Content, Message};
use minijinja::{Environment, ErrorKind, Value};
use serde::Serialize;

/// The name the template is stored under in its environment.
const NAME: &str = "chat";

/// The JSON file `name` of the model folder `dir` (`config.json`, `tokenizer_config.json`,
/// `preprocessor_config.json`, …), parsed; `None` when the folder has no such file. For the local backends
/// that read a Hugging Face folder (candle's LLaVA, ort) as [`ChatTemplate::source_in_folder`] does.
///
/// # Errors
/// [`Error::Io`] when the file cannot be read; [`Error::ModelFile`] (naming the file) when it is not JSON.
pub fn read_folder_json(dir: &Path, name: &str) -> Result<Option<serde_json::Value>, Error> {
    let path = dir.join(name);
    if !path.is_file() {
        return Ok(None);
    }
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| Error::model_file(&path, format!("not JSON: {e}")))
}

/// A parsed chat template, ready to render. Cost: parsing once at load; a render is a pass over the
/// template per prompt.
pub struct ChatTemplate {
    env: Environment<'static>,
    bos_token: String,
    eos_token: String,
    /// Where it came from, for error messages.
    origin: String,
}

impl std::fmt::Debug for ChatTemplate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChatTemplate")
            .field("origin", &self.origin)
            .finish_non_exhaustive()
    }
}

#[derive(Serialize)]
struct TemplateMessage<'a> {
    role: &'a str,
    content: String,
}

fn raise_exception(message: String) -> Result<Value, minijinja::Error> {
    Err(minijinja::Error::new(ErrorKind::InvalidOperation, message))
}

impl ChatTemplate {
    /// Parses `source`; `origin` names where it came from (for errors). The template is rendered once on a
    /// probe conversation so a template that cannot render fails here, not at the first request.
    ///
    /// # Errors
    /// [`Error::Config`] when the text is not a template minijinja can parse or render.
    pub fn new(
        source: &str,
        bos_token: &str,
        eos_token: &str,
        origin: impl Into<String>,
    ) -> Result<Self, Error> {
        let origin = origin.into();
        let mut env = Environment::new();
        env.set_trim_blocks(true);
        env.set_lstrip_blocks(true);
        env.set_unknown_method_callback(minijinja_contrib::pycompat::unknown_method_callback);
        minijinja_contrib::add_to_environment(&mut env);
        env.add_function("raise_exception", raise_exception);
        env.add_template_owned(NAME, source.to_owned())
            .map_err(|e| {
                Error::config(format!(
                    "the chat template from the {origin} does not parse: {e:#}"
                ))
            })?;
        let template = ChatTemplate {
            env,
            bos_token: bos_token.to_owned(),
            eos_token: eos_token.to_owned(),
            origin,
        };
        template.render(
            &[
                Message::system("s"),
                Message::user("u"),
                Message::assistant("a"),
                Message::user("u"),
            ],
            None,
        )?;
        Ok(template)
    }

    /// The template text of the model folder `dir` and the file it came from: `chat_template.jinja`, else
    /// the `chat_template` string of `chat_template.json`, else that of `tokenizer_config.json`; `None`
    /// when none of them has one.
    ///
    /// # Errors
    /// [`Error::Io`] when a file cannot be read; [`Error::ModelFile`] when a JSON file is not JSON.
    pub fn source_in_folder(dir: &Path) -> Result<Option<(String, String)>, Error> {
        let jinja = dir.join("chat_template.jinja");
        if jinja.is_file() {
            let text = std::fs::read_to_string(&jinja).map_err(|e| Error::io(&jinja, e))?;
            return Ok(Some((text, jinja.display().to_string())));
        }
        for name in ["chat_template.json", "tokenizer_config.json"] {
            let Some(json) = read_folder_json(dir, name)? else {
                continue;
            };
            if let Some(text) = json
                .get("chat_template")
                .and_then(serde_json::Value::as_str)
            {
                return Ok(Some((
                    text.to_owned(),
                    dir.join(name).display().to_string(),
                )));
            }
        }
        Ok(None)
    }

    /// The prompt text for `messages`, ending with the opening of the assistant's turn. Images are written as
    /// `image_marker`; with `None`, an image is [`Error::Unsupported`].
    ///
    /// # Errors
    /// [`Error::Config`] when the template raises or fails, or a text contains the image marker;
    /// [`Error::Unsupported`] for an image without a marker.
    pub fn render(
        &self,
        messages: &[Message],
        image_marker: Option<&str>,
    ) -> Result<String, Error> {
        let mut list = Vec::with_capacity(messages.len());
        for message in messages {
            let role = message.role.as_str();
            let mut content = String::new();
            for part in &message.content {
                match (part, image_marker) {
                    (Content::Text(text), Some(marker)) if text.contains(marker) => {
                        return Err(Error::config(format!(
                            "message text contains the image marker `{marker}`, which is reserved for images"
                        )));
                    }
                    (Content::Text(text), _) => content.push_str(text),
                    (Content::Image(_), Some(marker)) => content.push_str(marker),
                    (Content::Image(_), None) => {
                        return Err(Error::unsupported("images: this model takes text only"));
                    }
                }
            }
            list.push(TemplateMessage { role, content });
        }
        let template = self
            .env
            .get_template(NAME)
            .map_err(|e| Error::config(format!("chat template missing: {e}")))?;
        template
            .render(minijinja::context! {
                messages => list,
                add_generation_prompt => true,
                bos_token => self.bos_token,
                eos_token => self.eos_token,
            })
            .map_err(|e| {
                Error::config(format!(
                    "the chat template from the {} failed: {e:#}",
                    self.origin
                ))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SmolLM2-135M-Instruct's template as stored in its GGUF (`tokenizer.chat_template`).
    const SMOLLM2: &str = "{% for message in messages %}{% if loop.first and messages[0]['role'] != 'system' %}{{ '<|im_start|>system\nYou are a helpful AI assistant named SmolLM, trained by Hugging Face<|im_end|>\n' }}{% endif %}{{'<|im_start|>' + message['role'] + '\n' + message['content'] + '<|im_end|>' + '\n'}}{% endfor %}{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}";

    /// Gemma 3's template (abridged to the text path): a BOS, `user`/`model` turns, a system prompt folded
    /// into the first user turn, `.strip()` through pycompat.
    const GEMMA3: &str = "{{ bos_token }}{%- if messages[0]['role'] == 'system' -%}{%- set first_user_prefix = messages[0]['content'] + '\n\n' -%}{%- set loop_messages = messages[1:] -%}{%- else -%}{%- set first_user_prefix = \"\" -%}{%- set loop_messages = messages -%}{%- endif -%}{%- for message in loop_messages -%}{%- if (message['role'] == 'user') != (loop.index0 % 2 == 0) -%}{{ raise_exception(\"Conversation roles must alternate user/assistant/user/assistant/...\") }}{%- endif -%}{%- if (message['role'] == 'assistant') -%}{%- set role = \"model\" -%}{%- else -%}{%- set role = message['role'] -%}{%- endif -%}{{ '<start_of_turn>' + role + '\n' + (first_user_prefix if loop.first else \"\") }}{{ message['content'] | trim }}{{ '<end_of_turn>\n' }}{%- endfor -%}{%- if add_generation_prompt -%}{{'<start_of_turn>model\n'}}{%- endif -%}";

    #[test]
    fn folder_json_is_parsed_absent_or_a_model_file_error() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("config.json"),
            br#"{"model_type": "llava"}"#,
        )
        .unwrap();
        std::fs::write(dir.path().join("broken.json"), b"{\"model_type\":").unwrap();
        std::fs::create_dir(dir.path().join("folder.json")).unwrap();
        let json = read_folder_json(dir.path(), "config.json")
            .unwrap()
            .unwrap();
        assert_eq!(json["model_type"], "llava");
        assert!(
            read_folder_json(dir.path(), "absent.json")
                .unwrap()
                .is_none()
        );
        // A folder by that name is not the file.
        assert!(
            read_folder_json(dir.path(), "folder.json")
                .unwrap()
                .is_none()
        );
        let err = read_folder_json(dir.path(), "broken.json").unwrap_err();
        assert!(matches!(err, Error::ModelFile { .. }), "{err:?}");
        let text = err.to_string();
        assert!(
            text.contains("broken.json") && text.contains("not JSON"),
            "{text}"
        );
    }

    fn smollm2() -> ChatTemplate {
        ChatTemplate::new(SMOLLM2, "<|im_start|>", "<|im_end|>", "test").unwrap()
    }

    #[test]
    fn smollm2_renders_chatml_with_its_default_system_prompt() {
        let text = smollm2()
            .render(
                &[
                    Message::user("Hi"),
                    Message::assistant("Hello"),
                    Message::user("Bye"),
                ],
                None,
            )
            .unwrap();
        assert_eq!(
            text,
            "<|im_start|>system\nYou are a helpful AI assistant named SmolLM, trained by Hugging Face<|im_end|>\n\
             <|im_start|>user\nHi<|im_end|>\n<|im_start|>assistant\nHello<|im_end|>\n\
             <|im_start|>user\nBye<|im_end|>\n<|im_start|>assistant\n"
        );
    }

    #[test]
    fn an_explicit_system_message_renders_as_llama_cpps_chatml() {
        // llama.cpp's built-in ChatML path renders every message as `<|im_start|>ROLE\nTEXT<|im_end|>\n`;
        // with a system message first, SmolLM2's Jinja template gives exactly that.
        let text = smollm2()
            .render(&[Message::system("Be brief."), Message::user("Hi")], None)
            .unwrap();
        assert_eq!(
            text,
            "<|im_start|>system\nBe brief.<|im_end|>\n<|im_start|>user\nHi<|im_end|>\n<|im_start|>assistant\n"
        );
    }

    #[test]
    fn gemma3_folds_the_system_prompt_and_strips_with_pycompat() {
        let template = ChatTemplate::new(GEMMA3, "<bos>", "<eos>", "test").unwrap();
        let text = template
            .render(
                &[Message::system("Be brief."), Message::user("  Hi  ")],
                None,
            )
            .unwrap();
        assert_eq!(
            text,
            "<bos><start_of_turn>user\nBe brief.\n\nHi<end_of_turn>\n<start_of_turn>model\n"
        );
        let err = template
            .render(&[Message::user("a"), Message::user("b")], None)
            .unwrap_err();
        assert!(
            matches!(&err, Error::Config { reason, .. } if reason.contains("must alternate")),
            "{err}"
        );
    }

    #[test]
    fn python_string_methods_work() {
        let template = ChatTemplate::new(
            "{% for m in messages %}{{ m.content.strip().upper() }}{% if m.content.startswith(' x') %}!{% endif %}{% endfor %}",
            "",
            "",
            "test",
        )
        .unwrap();
        assert_eq!(
            template.render(&[Message::user(" xy ")], None).unwrap(),
            "XY!"
        );
    }

    #[test]
    fn images_need_a_marker_and_the_marker_is_reserved() {
        let template = smollm2();
        let image = std::sync::Arc::new(
            crate::scene::Observation::new(image::RgbImage::new(2, 2)).unwrap(),
        );
        let messages = [Message::user_with_image(image, "What is this?")];
        assert!(matches!(
            template.render(&messages, None),
            Err(Error::Unsupported { .. })
        ));
        let text = template.render(&messages, Some("<image>")).unwrap();
        assert!(
            text.contains("user\n<image>What is this?<|im_end|>"),
            "{text}"
        );
        assert!(matches!(
            template.render(&[Message::user("an <image> in text")], Some("<image>")),
            Err(Error::Config { .. })
        ));
    }

    #[test]
    fn bad_templates_are_config_errors() {
        for source in ["{% for %}", "{{ raise_exception('no') }}", "{{ 1 + 'a' }}"] {
            let err = ChatTemplate::new(source, "", "", "test").unwrap_err();
            assert!(matches!(err, Error::Config { .. }), "{source}: {err}");
        }
    }
}
