//! A flat token trie: every distinct token prefix once, in depth-first (lexicographic) order.
//!
//! Walking it over a DFA visits each shared prefix once, and a dead DFA state skips the whole subtree in
//! one jump (`skip`). Nodes are 12 bytes; the Qwen3 vocabulary (151k tokens) needs about 0.9 M nodes.

use super::Vocabulary;

/// One trie node: the edge byte into it, its depth (1 for children of the root), the index just past its
/// subtree, and where its tokens start in [`TokenTrie::sorted`] (they end where the next node's start).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Node {
    pub skip: u32,
    pub tokens: u32,
    pub depth: u16,
    pub byte: u8,
}

/// The trie of a vocabulary's text tokens (EOS and non-text ids are left out, and so are empty tokens).
#[derive(Clone, Debug)]
pub(crate) struct TokenTrie {
    /// Nodes in preorder, plus one sentinel at the end (its `tokens` is `sorted.len()`).
    pub nodes: Vec<Node>,
    /// Text token ids sorted by their bytes.
    pub sorted: Vec<u32>,
    /// The longest token, in bytes.
    pub max_depth: usize,
}

impl TokenTrie {
    pub fn new(vocabulary: &Vocabulary) -> TokenTrie {
        let mut sorted: Vec<u32> = (0..vocabulary.len() as u32)
            .filter(|&id| {
                !vocabulary.is_eos(id) && vocabulary.token_bytes(id).is_some_and(|b| !b.is_empty())
            })
            .collect();
        let text = |id: u32| vocabulary.token_bytes(id).unwrap_or_default();
        sorted.sort_unstable_by(|&a, &b| text(a).cmp(text(b)).then(a.cmp(&b)));
        // Tokens longer than u16::MAX bytes cannot be represented; none exist in practice, and
        // `Vocabulary::new` refuses them.
        let mut nodes: Vec<Node> = Vec::new();
        let mut path: Vec<usize> = Vec::new();
        let mut previous: &[u8] = &[];
        let mut max_depth = 0;
        for (k, &id) in sorted.iter().enumerate() {
            let bytes = text(id);
            max_depth = max_depth.max(bytes.len());
            let common = previous
                .iter()
                .zip(bytes)
                .take_while(|(a, b)| a == b)
                .count();
            while path.len() > common {
                let closed = path.pop().expect("path is longer than common");
                nodes[closed].skip = nodes.len() as u32;
            }
            for (depth, &byte) in bytes.iter().enumerate().skip(common) {
                path.push(nodes.len());
                nodes.push(Node {
                    skip: 0,
                    tokens: k as u32,
                    depth: depth as u16 + 1,
                    byte,
                });
            }
            previous = bytes;
        }
        for closed in path {
            nodes[closed].skip = nodes.len() as u32;
        }
        nodes.push(Node {
            skip: nodes.len() as u32 + 1,
            tokens: sorted.len() as u32,
            depth: 0,
            byte: 0,
        });
        TokenTrie {
            nodes,
            sorted,
            max_depth,
        }
    }

    /// Number of real nodes (without the sentinel).
    pub fn node_count(&self) -> usize {
        self.nodes.len() - 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vocab(tokens: &[&str]) -> Vocabulary {
        let mut list: Vec<Option<Vec<u8>>> =
            tokens.iter().map(|t| Some(t.as_bytes().to_vec())).collect();
        list.push(None);
        Vocabulary::new(list, vec![tokens.len() as u32]).unwrap()
    }

    /// Rebuilds every token's bytes from the preorder layout and checks each appears at its node.
    #[test]
    fn preorder_layout_spells_every_token() {
        let v = vocab(&["ab", "a", "abc", "b", "ab", "ba", "c"]);
        let trie = TokenTrie::new(&v);
        assert_eq!(trie.node_count(), 6); // a, ab, abc, b, ba, c
        let mut path: Vec<u8> = Vec::new();
        let mut found: Vec<(Vec<u8>, u32)> = Vec::new();
        for i in 0..trie.node_count() {
            let node = trie.nodes[i];
            path.truncate(node.depth as usize - 1);
            path.push(node.byte);
            for k in node.tokens..trie.nodes[i + 1].tokens {
                found.push((path.clone(), trie.sorted[k as usize]));
            }
            // skip lands on the first node not below this one.
            let after = node.skip as usize;
            assert!(after > i);
            assert!(trie.nodes[after].depth <= node.depth);
            for j in i + 1..after {
                assert!(trie.nodes[j].depth > node.depth);
            }
        }
        found.sort();
        let mut expected: Vec<(Vec<u8>, u32)> = (0..7u32)
            .map(|id| (v.token_bytes(id).unwrap().to_vec(), id))
            .collect();
        expected.sort();
        assert_eq!(found, expected);
        assert_eq!(trie.max_depth, 3);
    }

    #[test]
    fn eos_and_empty_tokens_are_left_out() {
        let v =
            Vocabulary::new(vec![Some(b"x".to_vec()), Some(Vec::new()), None], vec![2]).unwrap();
        let trie = TokenTrie::new(&v);
        assert_eq!(trie.sorted, vec![0]);
    }
}
