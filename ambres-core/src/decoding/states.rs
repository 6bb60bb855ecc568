//! A growable per-DFA-state table whose cells are set once and then read without a lock.
//!
//! A lazy DFA gains states while guides read the masks of the states they reached, so the table cannot be
//! a `Vec` sized at build time. It is a list of chunks, each twice as long as the one before, allocated on
//! first use: a cell never moves once it exists, so a reference to it stays valid while other threads add
//! states.

use std::sync::OnceLock;

/// Cells in the first chunk.
const FIRST: usize = 64;

/// Chunks: enough for `FIRST × (2^CHUNKS − 1)` states, far past any state limit.
const CHUNKS: usize = 40;

/// One chunk of cells, allocated on first use.
type Chunk<T> = OnceLock<Box<[OnceLock<T>]>>;

/// Per-state cells, each a [`OnceLock`].
pub(crate) struct StateTable<T> {
    chunks: Box<[Chunk<T>]>,
}

impl<T> std::fmt::Debug for StateTable<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StateTable")
            .field("known", &self.known())
            .finish()
    }
}

impl<T> Default for StateTable<T> {
    fn default() -> Self {
        StateTable {
            chunks: (0..CHUNKS).map(|_| OnceLock::new()).collect(),
        }
    }
}

/// Chunk and offset of cell `index`: chunk `c` holds cells `FIRST·(2^c − 1) .. FIRST·(2^(c+1) − 1)`.
#[inline]
fn locate(index: usize) -> (usize, usize) {
    let slot = index / FIRST + 1;
    let chunk = (usize::BITS - 1 - slot.leading_zeros()) as usize;
    (chunk, index - FIRST * ((1 << chunk) - 1))
}

impl<T> StateTable<T> {
    /// The cell of state `index` (its chunk allocated on first use).
    #[inline]
    pub fn cell(&self, index: usize) -> &OnceLock<T> {
        let (chunk, offset) = locate(index);
        let cells = self.chunks[chunk].get_or_init(|| {
            (0..FIRST << chunk)
                .map(|_| OnceLock::new())
                .collect::<Box<[_]>>()
        });
        &cells[offset]
    }

    /// The value of state `index`, if set (allocates nothing).
    #[inline]
    pub fn get(&self, index: usize) -> Option<&T> {
        let (chunk, offset) = locate(index);
        self.chunks.get(chunk)?.get()?[offset].get()
    }

    /// Number of cells set.
    pub fn known(&self) -> usize {
        self.chunks
            .iter()
            .filter_map(OnceLock::get)
            .map(|cells| cells.iter().filter(|c| c.get().is_some()).count())
            .sum()
    }

    /// Bytes of the chunks allocated so far (cells only, not what they point to).
    pub fn memory_bytes(&self) -> usize {
        self.chunks
            .iter()
            .filter_map(OnceLock::get)
            .map(|cells| cells.len() * std::mem::size_of::<OnceLock<T>>())
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_are_distinct_stable_and_cover_chunk_boundaries() {
        let table: StateTable<usize> = StateTable::default();
        let probes = [
            0,
            1,
            FIRST - 1,
            FIRST,
            3 * FIRST - 1,
            3 * FIRST,
            7 * FIRST,
            100_000,
        ];
        for &i in &probes {
            assert!(table.get(i).is_none());
            table.cell(i).set(i).unwrap();
        }
        for &i in &probes {
            assert_eq!(table.get(i), Some(&i));
        }
        assert_eq!(table.known(), probes.len());
        // Every index maps inside its chunk, and consecutive indexes to consecutive cells.
        for i in 0..20 * FIRST {
            let (chunk, offset) = locate(i);
            assert!(offset < FIRST << chunk, "{i}");
            if i > 0 {
                let (c0, o0) = locate(i - 1);
                assert!((c0 == chunk && o0 + 1 == offset) || (c0 + 1 == chunk && offset == 0));
            }
        }
        assert!(table.memory_bytes() > 0);
    }
}
