//! The keys or values of one attention layer, in a buffer with room to grow, shared by snapshots.
//!
//! candle-transformers' modules (and this crate's before) append a step's keys with `Tensor::cat`, which
//! copies the whole cache every step: O(n) bytes per token, O(n²) per reply. Here a step writes its
//! positions into spare room of the buffer and the cache is a view of the first `len` positions.
//!
//! Snapshots (`session.rs`: a cloned model value is a kept sequence) share the buffer. A handle may write
//! in place only at the buffer's high-water mark: positions past every other handle's view, which no
//! other handle reads. A handle behind the mark (a snapshot continued a second time, or after its live
//! session went on) copies its own positions into a new buffer first, so a kept sequence never changes.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use candle_core::{Result, Tensor};

/// The least room a new buffer gets past what it holds, in positions; it also gets half again what it
/// holds, so regrowing copies O(1) bytes per position on average.
const GROWTH: usize = 256;

/// A growing cache along dimension 2 of (batch, heads, positions, head_dim) tensors.
#[derive(Clone, Debug, Default)]
pub(crate) struct KvCache {
    /// `None` before the first append.
    stored: Option<Stored>,
}

#[derive(Clone, Debug)]
struct Stored {
    /// (batch, heads, capacity, head_dim), contiguous.
    buffer: Tensor,
    /// Positions written into `buffer` by any handle sharing it.
    written: Arc<AtomicUsize>,
    /// Positions this handle sees.
    len: usize,
}

impl KvCache {
    /// Positions held.
    pub(crate) fn len(&self) -> usize {
        self.stored.as_ref().map_or(0, |s| s.len)
    }

    /// Keeps only the first `len` positions (all of them when it holds fewer). The buffer is shared
    /// as before: the next append finds this handle behind the high-water mark and copies its positions
    /// into a new buffer, so other handles' positions stay as they are.
    pub(crate) fn truncate(&mut self, len: usize) {
        if let Some(stored) = &mut self.stored {
            stored.len = stored.len.min(len);
        }
    }

    /// Appends `new` (batch, heads, n, head_dim) after the positions held and returns all of them
    /// (batch, heads, len + n, head_dim).
    pub(crate) fn append(&mut self, new: &Tensor) -> Result<Tensor> {
        let new = new.contiguous()?;
        let (batch, heads, n, head_dim) = new.dims4()?;
        let len = self.len();
        let in_place = self.stored.as_ref().is_some_and(|s| {
            let (b, h, capacity, d) = s.buffer.dims4().unwrap_or_default();
            (b, h, d) == (batch, heads, head_dim)
                && len + n <= capacity
                && s.written
                    .compare_exchange(len, len + n, Ordering::AcqRel, Ordering::Acquire)
                    .is_ok()
        });
        if !in_place {
            let capacity = len + n + GROWTH.max((len + n) / 2);
            let buffer = Tensor::zeros(
                (batch, heads, capacity, head_dim),
                new.dtype(),
                new.device(),
            )?;
            if let Some(old) = &self.stored {
                buffer.slice_set(&old.buffer.narrow(2, 0, len)?.contiguous()?, 2, 0)?;
            }
            self.stored = Some(Stored {
                buffer,
                written: Arc::new(AtomicUsize::new(len + n)),
                len,
            });
        }
        let stored = self.stored.as_mut().expect("stored above");
        stored.buffer.slice_set(&new, 2, len)?;
        stored.len = len + n;
        stored.buffer.narrow(2, 0, len + n)
    }
}

/// Checks that a forward pass of `length` positions from `position` on may run: it evaluates at least one
/// position, ends within the `max_positions` the model has rotary tables for, and either starts over
/// (`position` 0) or continues right after the `cached` positions the cache holds.
pub(crate) fn check_positions(
    position: usize,
    length: usize,
    cached: usize,
    max_positions: usize,
) -> Result<()> {
    let end = position.saturating_add(length);
    if length == 0 || end > max_positions {
        candle_core::bail!("positions {position}..{end} are outside 1..={max_positions}");
    }
    if position != 0 && position != cached {
        candle_core::bail!("position {position} does not follow the {cached} cached positions");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn step(value: f32, n: usize) -> Tensor {
        Tensor::full(value, (1, 2, n, 3), &Device::Cpu).unwrap()
    }

    fn positions(t: &Tensor) -> Vec<f32> {
        // Each position's first value in the second head (all values of a step are equal).
        let t = t.squeeze(0).unwrap().to_vec3::<f32>().unwrap();
        t[1].iter().map(|row| row[0]).collect()
    }

    #[test]
    fn appends_keep_every_position_in_order() {
        let mut cache = KvCache::default();
        cache.append(&step(1.0, 2)).unwrap();
        let all = cache.append(&step(2.0, 1)).unwrap();
        assert_eq!(positions(&all), [1.0, 1.0, 2.0]);
        for i in 0..300 {
            cache.append(&step(i as f32, 1)).unwrap();
        }
        assert_eq!(cache.len(), 303, "grows past its first capacity");
        let all = cache.append(&step(-1.0, 1)).unwrap();
        assert_eq!(positions(&all)[..3], [1.0, 1.0, 2.0]);
        assert_eq!(positions(&all)[302..], [299.0, -1.0]);
    }

    #[test]
    fn a_snapshot_never_sees_what_a_later_handle_writes() {
        let mut live = KvCache::default();
        live.append(&step(1.0, 2)).unwrap();
        let snapshot = live.clone();
        live.append(&step(2.0, 1)).unwrap();
        // The snapshot continued a second time must not overwrite position 2 of `live`.
        let mut again = snapshot.clone();
        let other = again.append(&step(3.0, 1)).unwrap();
        assert_eq!(positions(&other), [1.0, 1.0, 3.0]);
        let mine = live.append(&step(4.0, 1)).unwrap();
        assert_eq!(positions(&mine), [1.0, 1.0, 2.0, 4.0]);
        assert_eq!(snapshot.len(), 2);
        let mut from_snapshot = snapshot;
        let view = from_snapshot.append(&step(5.0, 1)).unwrap();
        assert_eq!(positions(&view), [1.0, 1.0, 5.0]);
    }

    #[test]
    fn a_truncated_handle_continues_after_its_prefix_and_leaves_others_alone() {
        let mut live = KvCache::default();
        live.append(&step(1.0, 3)).unwrap();
        let kept = live.clone();
        let mut cut = live.clone();
        cut.truncate(9);
        assert_eq!(cut.len(), 3, "truncating past the end keeps all");
        cut.truncate(1);
        assert_eq!(cut.len(), 1);
        let view = cut.append(&step(2.0, 1)).unwrap();
        assert_eq!(positions(&view), [1.0, 2.0]);
        let view = live.append(&step(3.0, 1)).unwrap();
        assert_eq!(positions(&view), [1.0, 1.0, 1.0, 3.0]);
        assert_eq!(kept.len(), 3);
        let mut empty = KvCache::default();
        empty.truncate(0);
        assert_eq!(empty.len(), 0);
    }

    #[test]
    fn a_forward_pass_starts_over_or_continues_the_cache_within_the_tables() {
        assert!(check_positions(0, 3, 0, 8).is_ok());
        assert!(
            check_positions(0, 8, 5, 8).is_ok(),
            "position 0 starts over"
        );
        assert!(check_positions(5, 3, 5, 8).is_ok());
        let empty = check_positions(2, 0, 2, 8).unwrap_err().to_string();
        assert!(
            empty.contains("positions 2..2 are outside 1..=8"),
            "{empty}"
        );
        let past = check_positions(5, 4, 5, 8).unwrap_err().to_string();
        assert!(past.contains("positions 5..9 are outside 1..=8"), "{past}");
        let gap = check_positions(4, 1, 5, 8).unwrap_err().to_string();
        assert!(
            gap.contains("position 4 does not follow the 5 cached positions"),
            "{gap}"
        );
        let huge = check_positions(usize::MAX, 2, 0, 8)
            .unwrap_err()
            .to_string();
        assert!(huge.contains("are outside"), "{huge}");
    }
}
