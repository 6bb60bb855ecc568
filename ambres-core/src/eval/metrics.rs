//! The metrics of the paper, computed exactly, with every 0/0 case defined.
//!
//! - **Task-object grounding IoU**: `|A ∩ B| / |A ∪ B|` over the *sets* of object strings (turn-1 output `A`,
//!   the sample's `task_objects` `B`); duplicates count once; two empty sets give 1.
//! - **Ambiguity precision / recall / F1**, ambiguous being the positive class. With `tp`, `fp`, `fn`:
//!   precision = `tp / (tp + fp)`, recall = `tp / (tp + fn)`, F1 = `2PR / (P + R)`. The 0/0 cases:
//!   precision with nothing predicted ambiguous is 1 when there was nothing to find (`fn = 0`) and 0
//!   otherwise; recall with nothing ambiguous in the data is 1 when nothing was wrongly flagged (`fp = 0`)
//!   and 0 otherwise; F1 is 0 when precision + recall is 0. So a split with no ambiguous samples scores
//!   1/1/1 when the classifier flags none, and 0/0/0 when it flags any.
//! - **Resolution success**: over every sample that is ambiguous in the ground truth, whatever the
//!   classifier said, the fraction whose turn-3 object set equals `task_objects_gt` as a set; `None` when
//!   the data has no ambiguous sample.
//! - **Point accuracy**: the fraction of located objects whose first predicted point lies inside the
//!   object's instance mask (no point counts as a miss); `None` when nothing was located.

use std::collections::BTreeSet;

use serde::{Deserialize, Serialize};

/// IoU of two sets of object names (duplicates count once); two empty sets give 1.
pub fn set_iou<S: AsRef<str>, T: AsRef<str>>(predicted: &[S], truth: &[T]) -> f64 {
    let a: BTreeSet<&str> = predicted.iter().map(AsRef::as_ref).collect();
    let b: BTreeSet<&str> = truth.iter().map(AsRef::as_ref).collect();
    let union = a.union(&b).count();
    if union == 0 {
        return 1.0;
    }
    a.intersection(&b).count() as f64 / union as f64
}

/// Whether two lists name the same set of objects (order and duplicates ignored).
pub fn same_set<S: AsRef<str>, T: AsRef<str>>(a: &[S], b: &[T]) -> bool {
    let a: BTreeSet<&str> = a.iter().map(AsRef::as_ref).collect();
    let b: BTreeSet<&str> = b.iter().map(AsRef::as_ref).collect();
    a == b
}

/// Counts of a binary classification, ambiguous = positive.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Confusion {
    /// Ambiguous, predicted ambiguous.
    pub tp: usize,
    /// Clear, predicted ambiguous.
    pub fp: usize,
    /// Ambiguous, predicted clear.
    pub fn_: usize,
    /// Clear, predicted clear.
    pub tn: usize,
}

impl Confusion {
    /// Adds one sample.
    pub fn add(&mut self, truth: bool, predicted: bool) {
        match (truth, predicted) {
            (true, true) => self.tp += 1,
            (false, true) => self.fp += 1,
            (true, false) => self.fn_ += 1,
            (false, false) => self.tn += 1,
        }
    }

    /// Samples counted.
    pub fn total(&self) -> usize {
        self.tp + self.fp + self.fn_ + self.tn
    }

    /// `tp / (tp + fp)`; with no positive prediction, 1 when `fn = 0`, else 0.
    pub fn precision(&self) -> f64 {
        match self.tp + self.fp {
            0 => f64::from(u8::from(self.fn_ == 0)),
            d => self.tp as f64 / d as f64,
        }
    }

    /// `tp / (tp + fn)`; with no positive in the data, 1 when `fp = 0`, else 0.
    pub fn recall(&self) -> f64 {
        match self.tp + self.fn_ {
            0 => f64::from(u8::from(self.fp == 0)),
            d => self.tp as f64 / d as f64,
        }
    }

    /// The harmonic mean of precision and recall; 0 when both are 0.
    pub fn f1(&self) -> f64 {
        let (p, r) = (self.precision(), self.recall());
        if p + r == 0.0 {
            0.0
        } else {
            2.0 * p * r / (p + r)
        }
    }

    /// `(tp + tn) / total`; `None` when empty.
    pub fn accuracy(&self) -> Option<f64> {
        let n = self.total();
        (n > 0).then(|| (self.tp + self.tn) as f64 / n as f64)
    }
}

/// A running mean; `None` when empty.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Mean {
    /// Sum of the values.
    pub sum: f64,
    /// Number of values.
    pub count: usize,
}

impl Mean {
    /// Adds a value.
    pub fn add(&mut self, v: f64) {
        self.sum += v;
        self.count += 1;
    }

    /// Adds 1 for `true`, 0 for `false`.
    pub fn add_bool(&mut self, v: bool) {
        self.add(f64::from(u8::from(v)));
    }

    /// The mean, `None` when nothing was added.
    pub fn value(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iou_is_over_sets_and_both_empty_is_one() {
        assert_eq!(set_iou(&["a", "b"], &["b", "c"]), 1.0 / 3.0);
        assert_eq!(set_iou(&["a", "a", "b"], &["b", "a"]), 1.0);
        assert_eq!(set_iou::<&str, &str>(&[], &[]), 1.0);
        assert_eq!(set_iou(&["a"], &[] as &[&str]), 0.0);
        assert_eq!(set_iou(&[] as &[&str], &["a"]), 0.0);
        assert_eq!(
            set_iou(&["red block", "blue bowl"], &["block", "blue bowl"]),
            1.0 / 3.0
        );
        assert!(same_set(&["b", "a", "a"], &["a", "b"]));
        assert!(!same_set(&["a"], &["a", "b"]));
    }

    #[test]
    fn precision_recall_f1_by_hand() {
        // 3 TP, 1 FP, 2 FN, 4 TN: P = 3/4, R = 3/5, F1 = 2·0.75·0.6/1.35 = 2/3.
        let mut c = Confusion::default();
        for _ in 0..3 {
            c.add(true, true);
        }
        c.add(false, true);
        c.add(true, false);
        c.add(true, false);
        for _ in 0..4 {
            c.add(false, false);
        }
        assert_eq!((c.tp, c.fp, c.fn_, c.tn), (3, 1, 2, 4));
        assert_eq!(c.precision(), 0.75);
        assert_eq!(c.recall(), 0.6);
        assert!((c.f1() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(c.accuracy(), Some(0.7));
    }

    #[test]
    fn the_zero_over_zero_cases_are_defined() {
        // Nothing ambiguous, nothing flagged: perfect.
        let mut c = Confusion::default();
        c.add(false, false);
        assert_eq!((c.precision(), c.recall(), c.f1()), (1.0, 1.0, 1.0));
        // Nothing ambiguous, one flagged: P = 0/1, R undefined → 0, F1 0.
        c.add(false, true);
        assert_eq!((c.precision(), c.recall(), c.f1()), (0.0, 0.0, 0.0));
        // Ambiguous data, nothing flagged: P undefined → 0, R = 0.
        let mut c = Confusion::default();
        c.add(true, false);
        assert_eq!((c.precision(), c.recall(), c.f1()), (0.0, 0.0, 0.0));
        // Everything flagged: R = 1, P = base rate.
        let mut c = Confusion::default();
        c.add(true, true);
        c.add(false, true);
        assert_eq!((c.precision(), c.recall()), (0.5, 1.0));
        assert!((c.f1() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(Confusion::default().accuracy(), None);
    }

    #[test]
    fn means_are_none_when_empty() {
        let mut m = Mean::default();
        assert_eq!(m.value(), None);
        m.add_bool(true);
        m.add_bool(false);
        m.add(1.0);
        assert_eq!(m.value(), Some(2.0 / 3.0));
    }
}
