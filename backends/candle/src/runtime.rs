//! What this backend's models share: errors in core's error enum, and the store of evaluated sequences that
//! later sessions continue from.

use std::sync::Mutex;

use ambres_core::Error;
use ambres_core::model::{PrefixItem, PrefixReuse};

/// The backend name used in errors and model names.
pub(crate) const BACKEND: &str = "candle";

/// An [`Error::Model`] from this backend, keeping candle's error as its source.
pub(crate) fn candle_error(message: impl Into<String>, source: candle_core::Error) -> Error {
    Error::model_with_source(BACKEND, message, source)
}

/// The error of a session whose state a failed step left unusable (its cache may hold a partial evaluation).
pub(crate) fn state_lost() -> Error {
    Error::model(BACKEND, "session state lost after an error")
}

/// What every session checks before it evaluates a token it is asked to accept: that no failed step lost its
/// state (`alive`), that the id is one of the `vocabulary` ids, and that it is not `image`, the placeholder
/// (id, name) a vision-language prompt holds where an image's features go, which only an image may fill.
pub(crate) fn check_accepted(
    token: u32,
    alive: bool,
    vocabulary: usize,
    image: Option<(u32, &str)>,
) -> Result<(), Error> {
    if !alive {
        return Err(state_lost());
    }
    if token as usize >= vocabulary {
        return Err(Error::model(
            BACKEND,
            format!("token id {token} is outside the vocabulary of {vocabulary}"),
        ));
    }
    if let Some((id, name)) = image
        && token == id
    {
        return Err(Error::model(
            BACKEND,
            format!("the {name} token {id} cannot be accepted as text"),
        ));
    }
    Ok(())
}

/// How many evaluated sequences a model keeps: the end of the last two sessions' prompts and generations,
/// which is what the turns of one dialogue and the locator's fresh conversations continue from.
const KEPT_SEQUENCES: usize = 4;

/// An evaluated sequence: its items, the model state holding it (a KV cache), and the logits after its last
/// item.
#[derive(Clone)]
pub(crate) struct Snapshot<S> {
    pub(crate) items: Vec<PrefixItem>,
    pub(crate) state: S,
    pub(crate) logits: Vec<f32>,
}

/// Sequences evaluated by earlier sessions, most recent first, at most `limit` of them.
///
/// candle-transformers' caches can be continued but not cut back to a shorter prefix, so a session takes the
/// longest kept sequence that is all a prefix of its prompt ([`Snapshots::take_longest_prefix`]) and
/// evaluates only the rest; a kept sequence carries its logits, so a prompt equal to one is evaluated no
/// further. A state whose cache can be cut (this crate's llama module) takes the longest common prefix
/// instead, as llama.cpp does ([`Snapshots::take_longest_common_prefix`]). Cloning a state is
/// cheap (weights and cache tensors are reference-counted) and a clone is a snapshot: evaluating after it
/// builds new cache tensors.
pub(crate) struct Snapshots<S> {
    limit: usize,
    kept: Mutex<Vec<Snapshot<S>>>,
}

impl<S: Clone> Snapshots<S> {
    /// The store of a model: [`KEPT_SEQUENCES`] with KV-cache reuse, none without (every session then
    /// evaluates its whole prompt).
    pub(crate) fn new(reuse_kv_cache: bool) -> Self {
        Snapshots::with_limit(if reuse_kv_cache { KEPT_SEQUENCES } else { 0 })
    }

    fn with_limit(limit: usize) -> Self {
        Snapshots {
            limit,
            kept: Mutex::new(Vec::new()),
        }
    }

    /// Takes out the longest kept sequence that is a prefix of `prompt`, with what of the prompt it holds.
    /// Cost: one comparison per kept item.
    pub(crate) fn take_longest_prefix(
        &self,
        prompt: &[PrefixItem],
    ) -> Option<(PrefixReuse, Snapshot<S>)> {
        self.take_best(|kept| PrefixReuse::continuing(kept, prompt))
    }

    /// Takes out the kept sequence that shares the longest prefix with `prompt`, the most recent among
    /// equals, with what of it to keep ([`PrefixReuse::plan`]: never the prompt's last item), for a state
    /// whose cache can be cut back to that prefix. llama.cpp plans its one context (its last sequence)
    /// the same way, so where the most recent kept sequence shares the longest prefix, as in one dialogue
    /// after another, a backend that cuts evaluates the same positions in the same batches as llama.cpp
    /// does; where an older one shares more, it keeps more. Cost: one comparison per kept item.
    pub(crate) fn take_longest_common_prefix(
        &self,
        prompt: &[PrefixItem],
    ) -> Option<(PrefixReuse, Snapshot<S>)> {
        self.take_best(|kept| Some(PrefixReuse::plan(kept, prompt)).filter(|p| p.keep() > 0))
    }

    /// The kept sequence whose `plan` keeps the most, the most recent among equals. A sequence the
    /// session will cut (keeping less than all of it) stays kept for the dialogue it came from (a clone is
    /// cheap, and the cut copies on write); one it continues whole is taken out, the session keeps its
    /// extension.
    fn take_best(
        &self,
        plan: impl Fn(&[PrefixItem]) -> Option<PrefixReuse>,
    ) -> Option<(PrefixReuse, Snapshot<S>)> {
        let mut kept = self.kept.lock().ok()?;
        let mut best: Option<(usize, PrefixReuse)> = None;
        for (i, snapshot) in kept.iter().enumerate() {
            if let Some(p) = plan(&snapshot.items)
                && best.is_none_or(|(_, b)| p.keep() > b.keep())
            {
                best = Some((i, p));
            }
        }
        let (i, plan) = best?;
        if plan.keep() < kept[i].items.len() {
            return Some((plan, kept[i].clone()));
        }
        Some((plan, kept.remove(i)))
    }

    /// Keeps a copy of a sequence as the most recent one, dropping an equal one kept before and the oldest
    /// beyond the limit.
    pub(crate) fn keep(
        &self,
        items: impl IntoIterator<Item = PrefixItem>,
        state: &S,
        logits: &[f32],
    ) {
        if self.limit == 0 {
            return;
        }
        let Ok(mut kept) = self.kept.lock() else {
            return;
        };
        let items: Vec<PrefixItem> = items.into_iter().collect();
        kept.retain(|s| s.items != items);
        kept.insert(
            0,
            Snapshot {
                items,
                state: state.clone(),
                logits: logits.to_vec(),
            },
        );
        kept.truncate(self.limit);
    }

    /// Forgets every kept sequence.
    pub(crate) fn clear(&self) {
        if let Ok(mut kept) = self.kept.lock() {
            kept.clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tokens(ids: &[u32]) -> Vec<PrefixItem> {
        ids.iter().map(|&t| PrefixItem::Token(t)).collect()
    }

    fn kept_states(store: &Snapshots<&'static str>) -> Vec<&'static str> {
        store.kept.lock().unwrap().iter().map(|s| s.state).collect()
    }

    #[test]
    fn a_session_takes_the_longest_kept_prefix_of_its_prompt() {
        let store = Snapshots::with_limit(4);
        store.keep(tokens(&[1, 2]), &"short", &[0.5]);
        store.keep(tokens(&[1, 2, 3, 4]), &"long", &[1.5]);
        store.keep(tokens(&[1, 9, 3, 4, 5]), &"diverged", &[2.5]);
        store.keep(tokens(&[1, 2, 3, 4, 5, 6, 7]), &"past the prompt", &[3.5]);
        let prompt = tokens(&[1, 2, 3, 4, 5]);
        let (plan, taken) = store.take_longest_prefix(&prompt).unwrap();
        assert_eq!((plan.keep(), taken.state), (4, "long"));
        assert_eq!(
            (taken.items, taken.logits),
            (tokens(&[1, 2, 3, 4]), vec![1.5])
        );
        // Taken out: the next best is the shorter one.
        assert_eq!(
            kept_states(&store),
            ["past the prompt", "diverged", "short"]
        );
        let (plan, taken) = store.take_longest_prefix(&prompt).unwrap();
        assert_eq!((plan.keep(), taken.state), (2, "short"));
        assert!(store.take_longest_prefix(&prompt).is_none());
        assert!(store.take_longest_prefix(&tokens(&[7])).is_none());
    }

    #[test]
    fn a_prompt_equal_to_a_kept_sequence_takes_all_of_it() {
        let store = Snapshots::with_limit(4);
        store.keep(tokens(&[1, 2, 3]), &"turn 1", &[0.25]);
        let (plan, taken) = store.take_longest_prefix(&tokens(&[1, 2, 3])).unwrap();
        assert_eq!(
            (plan.keep(), plan.positions(), taken.state),
            (3, 3, "turn 1")
        );
    }

    #[test]
    fn a_state_that_cuts_takes_the_longest_common_prefix_less_the_last_prompt_item() {
        let store = Snapshots::with_limit(4);
        store.keep(tokens(&[1, 2, 3]), &"prompt", &[]);
        store.keep(tokens(&[1, 2, 3, 4, 5, 6]), &"generation", &[]);
        store.keep(tokens(&[1, 2, 9]), &"other", &[]);
        // The prompt re-tokenizes the reply: it shares 1..=4 with the generation.
        let prompt = tokens(&[1, 2, 3, 4, 7, 8]);
        let (plan, taken) = store.take_longest_common_prefix(&prompt).unwrap();
        assert_eq!(
            (plan.keep(), plan.positions(), taken.state),
            (4, 4, "generation")
        );
        // A prompt equal to a kept sequence keeps all but its last item (evaluated again for its logits).
        let (plan, taken) = store
            .take_longest_common_prefix(&tokens(&[1, 2, 3]))
            .unwrap();
        assert_eq!(
            (plan.keep(), taken.state),
            (2, "other"),
            "the most recent of equals"
        );
        // A sequence that is cut stays kept for its own dialogue; one continued whole is taken out.
        assert_eq!(kept_states(&store), ["other", "generation", "prompt"]);
        let (plan, taken) = store
            .take_longest_common_prefix(&tokens(&[1, 2, 3, 4, 5, 6, 7]))
            .unwrap();
        assert_eq!((plan.keep(), taken.state), (6, "generation"));
        assert_eq!(kept_states(&store), ["other", "prompt"]);
        assert!(
            store.take_longest_common_prefix(&tokens(&[1])).is_none(),
            "nothing to keep"
        );
        assert!(store.take_longest_common_prefix(&tokens(&[5, 6])).is_none());
    }

    #[test]
    fn keeping_drops_an_equal_sequence_and_the_oldest_beyond_the_limit() {
        let store = Snapshots::with_limit(3);
        store.keep(tokens(&[1]), &"a", &[]);
        store.keep(tokens(&[2]), &"b", &[]);
        store.keep(tokens(&[1]), &"a again", &[]);
        assert_eq!(kept_states(&store), ["a again", "b"]);
        store.keep(tokens(&[3]), &"c", &[]);
        store.keep(tokens(&[4]), &"d", &[]);
        assert_eq!(kept_states(&store), ["d", "c", "a again"]);
        store.clear();
        assert!(kept_states(&store).is_empty());
    }

    fn message(result: Result<(), Error>) -> String {
        match result {
            Err(Error::Model { message, .. }) => message,
            other => panic!("expected Error::Model, got {other:?}"),
        }
    }

    #[test]
    fn an_accepted_token_is_a_text_id_of_a_live_session() {
        assert!(check_accepted(9, true, 10, Some((7, "image"))).is_ok());
        assert!(check_accepted(7, true, 10, None).is_ok());
        assert_eq!(
            message(check_accepted(10, true, 10, None)),
            "token id 10 is outside the vocabulary of 10"
        );
        assert_eq!(
            message(check_accepted(7, true, 10, Some((7, "image-pad")))),
            "the image-pad token 7 cannot be accepted as text"
        );
        assert_eq!(
            message(check_accepted(1, false, 10, None)),
            "session state lost after an error"
        );
    }

    #[test]
    fn a_store_of_none_keeps_nothing() {
        let store = Snapshots::with_limit(0);
        store.keep(tokens(&[1, 2]), &"a", &[]);
        assert!(store.take_longest_prefix(&tokens(&[1, 2, 3])).is_none());
    }
}
