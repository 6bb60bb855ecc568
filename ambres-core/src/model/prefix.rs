//! KV-cache reuse across requests: what a local session keeps of what its cache already holds.
//!
//! The turns of one AmbRes dialogue extend each other (the previous prompt, the reply, the next user
//! message) and the locator's fresh conversations share the image, so most of each prompt is already in
//! the cache. A local backend describes its evaluated sequence and a new prompt as [`PrefixItem`]s (token
//! ids and image identities, never text, so a kept prefix is exactly what a fresh evaluation computes) and
//! asks [`PrefixReuse::plan`] what to keep and what to evaluate.

use crate::scene::ObservationId;

/// One position-bearing piece of an evaluated sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PrefixItem {
    /// A text token.
    Token(u32),
    /// An image, by [`Observation::id`](crate::scene::Observation::id), and how many positions its
    /// embeddings take.
    Image {
        /// The image's identity.
        id: ObservationId,
        /// Positions its embeddings take.
        positions: u32,
    },
}

impl PrefixItem {
    /// Positions this item takes (1 for a token).
    pub fn positions(&self) -> u32 {
        match self {
            PrefixItem::Token(_) => 1,
            PrefixItem::Image { positions, .. } => *positions,
        }
    }
}

/// What a new prompt keeps of a cache: its first `keep` items (`positions` positions), evaluating the rest.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PrefixReuse {
    keep: usize,
    positions: u64,
}

impl PrefixReuse {
    /// The longest common prefix of `cached` and `prompt`, less the prompt's last item, which is always
    /// evaluated (its logits predict the first generated token). Cost: one comparison per kept item.
    pub fn plan(cached: &[PrefixItem], prompt: &[PrefixItem]) -> Self {
        let common = cached
            .iter()
            .zip(prompt)
            .take_while(|(a, b)| a == b)
            .count();
        PrefixReuse::keeping(prompt, common.min(prompt.len().saturating_sub(1)))
    }

    /// All of `cached` when it is a prefix of `prompt` (or equal to it), `None` otherwise: for a backend whose
    /// cache can be continued but not cut, and that kept the logits after the cached sequence's last item, so
    /// a prompt equal to it needs no evaluation. Cost: one comparison per cached item.
    pub fn continuing(cached: &[PrefixItem], prompt: &[PrefixItem]) -> Option<Self> {
        prompt
            .starts_with(cached)
            .then(|| PrefixReuse::keeping(prompt, cached.len()))
    }

    /// Keeps the first `keep` items of `prompt` (at most all): for a backend that must keep less than
    /// [`PrefixReuse::plan`] allows (one that evaluates images only as part of a whole prompt keeps none
    /// when an image is left to evaluate; one whose memory cannot drop a suffix keeps none).
    pub fn keeping(prompt: &[PrefixItem], keep: usize) -> Self {
        let keep = keep.min(prompt.len());
        PrefixReuse {
            keep,
            positions: prompt[..keep]
                .iter()
                .map(|i| u64::from(i.positions()))
                .sum(),
        }
    }

    /// Items of the prompt taken from the cache.
    pub fn keep(&self) -> usize {
        self.keep
    }

    /// Positions those items take: where evaluation of the rest starts.
    pub fn positions(&self) -> u64 {
        self.positions
    }

    /// The part of `prompt` to evaluate.
    pub fn rest<'a>(&self, prompt: &'a [PrefixItem]) -> &'a [PrefixItem] {
        &prompt[self.keep.min(prompt.len())..]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(seed: u8, positions: u32) -> PrefixItem {
        let pixels = image::RgbImage::from_pixel(2, 2, image::Rgb([seed, 0, 0]));
        PrefixItem::Image {
            id: ObservationId::of_image(&pixels),
            positions,
        }
    }

    fn tokens(ids: &[u32]) -> Vec<PrefixItem> {
        ids.iter().map(|&t| PrefixItem::Token(t)).collect()
    }

    #[test]
    fn keeps_the_common_prefix_but_never_the_last_prompt_item() {
        let cached = [vec![image(1, 10)], tokens(&[1, 2, 3, 4])].concat();
        let next_turn = [vec![image(1, 10)], tokens(&[1, 2, 3, 4, 5, 6])].concat();
        let plan = PrefixReuse::plan(&cached, &next_turn);
        assert_eq!((plan.keep(), plan.positions()), (5, 14));
        assert_eq!(plan.rest(&next_turn), &tokens(&[5, 6])[..]);
        // The same prompt again: its last token is evaluated anew.
        let again = PrefixReuse::plan(&cached, &cached);
        assert_eq!((again.keep(), again.positions()), (4, 13));
        // Another image: nothing is kept.
        let other = [vec![image(2, 10)], tokens(&[1, 2, 3, 4])].concat();
        assert_eq!(PrefixReuse::plan(&cached, &other).keep(), 0);
        // A diverging token.
        let diverged = [vec![image(1, 10)], tokens(&[1, 9, 3])].concat();
        assert_eq!(PrefixReuse::plan(&cached, &diverged).positions(), 11);
        assert_eq!(PrefixReuse::plan(&[], &diverged).keep(), 0);
        assert_eq!(PrefixReuse::plan(&cached, &[]).keep(), 0);
    }

    #[test]
    fn continuing_keeps_a_whole_prefix_or_nothing() {
        let cached = [vec![image(1, 10)], tokens(&[1, 2])].concat();
        let longer = [cached.clone(), tokens(&[3])].concat();
        let plan = PrefixReuse::continuing(&cached, &longer).unwrap();
        assert_eq!((plan.keep(), plan.positions()), (3, 12));
        assert_eq!(plan.rest(&longer), &tokens(&[3])[..]);
        // Equal: all of it, nothing left to evaluate (unlike `plan`, which keeps the last item back).
        let equal = PrefixReuse::continuing(&cached, &cached).unwrap();
        assert_eq!((equal.keep(), equal.positions()), (3, 12));
        assert!(equal.rest(&cached).is_empty());
        // A cache that diverges or runs past the prompt cannot be cut back: nothing.
        assert_eq!(PrefixReuse::continuing(&longer, &cached), None);
        let diverged = [vec![image(1, 10)], tokens(&[1, 9, 3])].concat();
        assert_eq!(PrefixReuse::continuing(&cached, &diverged), None);
        assert_eq!(
            PrefixReuse::continuing(&[], &cached).map(|p| p.keep()),
            Some(0)
        );
    }

    #[test]
    fn keeping_less_recounts_positions() {
        let prompt = [vec![image(1, 10)], tokens(&[1, 2])].concat();
        assert_eq!(PrefixReuse::keeping(&prompt, 1).positions(), 10);
        assert_eq!(PrefixReuse::keeping(&prompt, 0).positions(), 0);
        assert_eq!(PrefixReuse::keeping(&prompt, 99).keep(), 3);
    }
}
