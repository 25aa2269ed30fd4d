//! Summaries of per-slice and per-request numbers (percentiles, means) and
//! the exactly-one-reply ledger the soak test checks the server against.

use std::collections::BTreeMap;

use serde::Serialize;

/// The `q`-th percentile (0..=100) of `values` by linear interpolation
/// between closest ranks (NumPy's default). `None` when empty or when `q`
/// or a value is not finite.
pub fn percentile(values: &[f64], q: f64) -> Option<f64> {
    if values.is_empty() || !(0.0..=100.0).contains(&q) || values.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    Some(percentile_sorted(&sorted, q))
}

fn percentile_sorted(sorted: &[f64], q: f64) -> f64 {
    let rank = q / 100.0 * (sorted.len() - 1) as f64;
    let lo = rank.floor() as usize;
    let hi = rank.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (rank - lo as f64)
}

/// Count, mean and order statistics of one quantity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Summary {
    pub n: usize,
    pub mean: f64,
    pub min: f64,
    pub p50: f64,
    pub p95: f64,
    pub p99: f64,
    pub max: f64,
}

impl Summary {
    /// `None` for no values; non-finite values are left out (and so not counted).
    pub fn of(values: &[f64]) -> Option<Summary> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(Summary {
            n: v.len(),
            mean: v.iter().sum::<f64>() / v.len() as f64,
            min: v[0],
            p50: percentile_sorted(&v, 50.0),
            p95: percentile_sorted(&v, 95.0),
            p99: percentile_sorted(&v, 99.0),
            max: v[v.len() - 1],
        })
    }
}

/// Which navigators were sent and which replies came back, per session.
#[derive(Debug, Default, Clone)]
pub struct ReplyLedger {
    /// (session, index) → replies received for it.
    sent: BTreeMap<(String, u32), u32>,
    unexpected: u64,
}

/// The ledger's verdict: every request must have exactly one reply.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct LedgerReport {
    pub sent: u64,
    /// Requests with exactly one reply.
    pub answered_once: u64,
    /// Requests with no reply at all.
    pub lost: u64,
    /// Replies beyond the first for a request.
    pub duplicates: u64,
    /// Replies for a request never sent.
    pub unexpected: u64,
}

impl LedgerReport {
    pub fn is_clean(&self) -> bool {
        self.lost == 0 && self.duplicates == 0 && self.unexpected == 0
    }
}

impl ReplyLedger {
    /// Notes a request; a repeated (session, index) is a client bug and is
    /// reported by returning false.
    pub fn sent(&mut self, session: &str, index: u32) -> bool {
        let key = (session.to_string(), index);
        if self.sent.contains_key(&key) {
            return false;
        }
        self.sent.insert(key, 0);
        true
    }

    pub fn received(&mut self, session: &str, index: u32) {
        match self.sent.get_mut(&(session.to_string(), index)) {
            Some(n) => *n += 1,
            None => self.unexpected += 1,
        }
    }

    pub fn merge(&mut self, other: ReplyLedger) {
        for (k, n) in other.sent {
            *self.sent.entry(k).or_insert(0) += n;
        }
        self.unexpected += other.unexpected;
    }

    pub fn report(&self) -> LedgerReport {
        let mut r = LedgerReport {
            sent: self.sent.len() as u64,
            unexpected: self.unexpected,
            ..Default::default()
        };
        for &n in self.sent.values() {
            match n {
                0 => r.lost += 1,
                1 => r.answered_once += 1,
                more => {
                    r.answered_once += 1;
                    r.duplicates += u64::from(more - 1);
                }
            }
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_interpolate_between_ranks() {
        let v = [4.0, 1.0, 3.0, 2.0, 5.0];
        assert_eq!(percentile(&v, 0.0), Some(1.0));
        assert_eq!(percentile(&v, 50.0), Some(3.0));
        assert_eq!(percentile(&v, 100.0), Some(5.0));
        assert_eq!(percentile(&v, 25.0), Some(2.0));
        // 1..=100: the 99th percentile lies between 99 and 100.
        let w: Vec<f64> = (1..=100).map(f64::from).collect();
        let p99 = percentile(&w, 99.0).expect("p99");
        assert!((p99 - 99.01).abs() < 1e-9, "{p99}");
        assert_eq!(percentile(&[7.0], 99.0), Some(7.0));
        assert_eq!(percentile(&[], 50.0), None);
        assert_eq!(percentile(&v, 101.0), None);
        assert_eq!(percentile(&[1.0, f64::NAN], 50.0), None);
    }

    #[test]
    fn summary_skips_non_finite_values() {
        let s = Summary::of(&[1.0, f64::NAN, 3.0, f64::INFINITY, 2.0]).expect("values");
        assert_eq!(s.n, 3);
        assert_eq!((s.mean, s.min, s.p50, s.max), (2.0, 1.0, 2.0, 3.0));
        assert_eq!(Summary::of(&[f64::NAN]), None);
    }

    #[test]
    fn ledger_counts_lost_duplicate_and_unexpected_replies() {
        let mut l = ReplyLedger::default();
        for k in 0..4 {
            assert!(l.sent("a", k));
        }
        assert!(!l.sent("a", 2), "a repeated request is refused");
        assert!(l.sent("b", 0));
        l.received("a", 0);
        l.received("a", 1);
        l.received("a", 1);
        l.received("a", 1);
        l.received("a", 3);
        l.received("b", 0);
        l.received("b", 9);
        l.received("c", 0);
        let r = l.report();
        assert_eq!(
            r,
            LedgerReport {
                sent: 5,
                answered_once: 4,
                lost: 1,
                duplicates: 2,
                unexpected: 2,
            }
        );
        assert!(!r.is_clean());
        let mut clean = ReplyLedger::default();
        clean.sent("x", 0);
        clean.received("x", 0);
        assert!(clean.report().is_clean());
        // Merging two session ledgers keeps their counts.
        let mut other = ReplyLedger::default();
        other.sent("y", 0);
        clean.merge(other);
        assert_eq!(clean.report().lost, 1);
    }
}
