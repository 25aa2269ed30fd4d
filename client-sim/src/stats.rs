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

/// Mean and sample standard deviation (n − 1 in the denominator; 0 for one
/// value). `None` for no values or a non-finite one.
pub fn mean_sd(values: &[f64]) -> Option<(f64, f64)> {
    if values.is_empty() || values.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() == 1 {
        return Some((mean, 0.0));
    }
    let ss: f64 = values.iter().map(|v| (v - mean).powi(2)).sum();
    Some((mean, (ss / (n - 1.0)).sqrt()))
}

/// How a Wilcoxon p-value was computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum WilcoxonMethod {
    /// The exact null distribution of the signed-rank sum (all 2ⁿ sign patterns).
    Exact,
    /// The normal approximation with the tie correction of the variance and
    /// no continuity correction.
    Normal,
}

/// A paired, two-sided Wilcoxon signed-rank test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Wilcoxon {
    /// Pairs given.
    pub n_pairs: usize,
    /// Pairs with a non-zero difference (zero differences are dropped
    /// before ranking: Wilcoxon's original rule, scipy's `zero_method="wilcox"`).
    pub n_nonzero: usize,
    /// min(W+, W−), as scipy reports it for a two-sided test.
    pub statistic: f64,
    pub p_value: f64,
    pub method: WilcoxonMethod,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsError {
    #[error("paired samples differ in length: {0} and {1}")]
    LengthMismatch(usize, usize),
    #[error("paired samples must be finite (pair {0})")]
    NotFinite(usize),
}

/// Largest number of non-zero pairs for the exact distribution.
pub const WILCOXON_EXACT_MAX_N: usize = 50;

/// Paired two-sided Wilcoxon signed-rank test of `x − y`. Zero differences
/// are dropped; tied |differences| get their average rank. The p-value is
/// exact when at most [`WILCOXON_EXACT_MAX_N`] pairs remain, none were
/// zero and none tie (where the exact null distribution holds), and from the
/// normal approximation otherwise. With no non-zero difference, p = 1.
pub fn wilcoxon_signed_rank(x: &[f64], y: &[f64]) -> Result<Wilcoxon, StatsError> {
    let auto = |d: &[f64], zeros: bool, ties: bool| {
        if d.len() <= WILCOXON_EXACT_MAX_N && !zeros && !ties {
            WilcoxonMethod::Exact
        } else {
            WilcoxonMethod::Normal
        }
    };
    wilcoxon_with(x, y, auto)
}

/// The same test with the method forced (for comparison with references).
pub fn wilcoxon_signed_rank_by(
    x: &[f64],
    y: &[f64],
    method: WilcoxonMethod,
) -> Result<Wilcoxon, StatsError> {
    wilcoxon_with(x, y, |_, _, _| method)
}

fn wilcoxon_with(
    x: &[f64],
    y: &[f64],
    choose: impl Fn(&[f64], bool, bool) -> WilcoxonMethod,
) -> Result<Wilcoxon, StatsError> {
    if x.len() != y.len() {
        return Err(StatsError::LengthMismatch(x.len(), y.len()));
    }
    if let Some(i) = (0..x.len()).find(|&i| !x[i].is_finite() || !y[i].is_finite()) {
        return Err(StatsError::NotFinite(i));
    }
    let all: Vec<f64> = x.iter().zip(y).map(|(a, b)| a - b).collect();
    let d: Vec<f64> = all.iter().copied().filter(|v| *v != 0.0).collect();
    let zeros = d.len() < all.len();
    let n = d.len();
    // Average ranks of |d|, and the tie groups' sizes for the variance.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| d[a].abs().total_cmp(&d[b].abs()));
    let mut ranks = vec![0.0; n];
    let mut tie_term = 0.0;
    let mut ties = false;
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && d[order[j + 1]].abs() == d[order[i]].abs() {
            j += 1;
        }
        let t = (j - i + 1) as f64;
        if t > 1.0 {
            ties = true;
            tie_term += t * t * t - t;
        }
        let avg = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            ranks[k] = avg;
        }
        i = j + 1;
    }
    let w_plus: f64 = (0..n).filter(|&k| d[k] > 0.0).map(|k| ranks[k]).sum();
    let total = n as f64 * (n as f64 + 1.0) / 2.0;
    let statistic = w_plus.min(total - w_plus);
    let method = choose(&d, zeros, ties);
    let p_value = if n == 0 {
        1.0
    } else {
        match method {
            WilcoxonMethod::Exact => {
                // counts[s]: sign patterns whose positive ranks sum to s, as
                // probabilities (2⁵⁰ overflows no f64).
                let max = n * (n + 1) / 2;
                let mut dist = vec![0.0f64; max + 1];
                dist[0] = 1.0;
                for r in 1..=n {
                    for s in (r..=max).rev() {
                        dist[s] = 0.5 * (dist[s] + dist[s - r]);
                    }
                    for v in dist.iter_mut().take(r) {
                        *v *= 0.5;
                    }
                }
                // The statistic is integral here: no ties.
                let t = statistic.round() as usize;
                let cdf: f64 = dist[..=t.min(max)].iter().sum();
                (2.0 * cdf).min(1.0)
            }
            WilcoxonMethod::Normal => {
                let nf = n as f64;
                let mean = nf * (nf + 1.0) / 4.0;
                let var = nf * (nf + 1.0) * (2.0 * nf + 1.0) / 24.0 - tie_term / 48.0;
                if var <= 0.0 {
                    1.0
                } else {
                    let z = (statistic - mean) / var.sqrt();
                    erfc(z.abs() / std::f64::consts::SQRT_2).min(1.0)
                }
            }
        }
    };
    Ok(Wilcoxon {
        n_pairs: x.len(),
        n_nonzero: n,
        statistic,
        p_value,
        method,
    })
}

/// Complementary error function: the Numerical Recipes `erfcc` Chebyshev
/// fit (fractional error below 1.2e-7, ample for p-values).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let r = t * poly.exp();
    if x >= 0.0 { r } else { 2.0 - r }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Expected values from scipy 1.17.1, scipy.stats.wilcoxon(x, y,
    // method=...) with its defaults otherwise (two-sided, zero_method="wilcox",
    // correction=False).
    const A: [f64; 10] = [1.83, 0.50, 1.62, 2.48, 1.68, 1.88, 1.55, 3.06, 1.30, 2.01];
    // 3.14 is a measurement here, not π.
    #[allow(clippy::approx_constant)]
    const B: [f64; 10] = [0.878, 0.647, 0.598, 2.05, 1.06, 1.29, 1.06, 3.14, 1.29, 1.7];

    #[test]
    fn wilcoxon_exact_matches_scipy() {
        // scipy.stats.wilcoxon(A, B) (method="auto" → exact): 5.0, 0.01953125
        let w = wilcoxon_signed_rank(&A, &B).expect("test");
        assert_eq!(w.method, WilcoxonMethod::Exact);
        assert_eq!(w.statistic, 5.0);
        assert!((w.p_value - 0.01953125).abs() < 1e-12, "{}", w.p_value);
        // scipy.stats.wilcoxon(A, B, method="approx"): 0.02182427562605354
        let a = wilcoxon_signed_rank_by(&A, &B, WilcoxonMethod::Normal).expect("test");
        assert!(
            (a.p_value - 0.02182427562605354).abs() < 1e-6,
            "{}",
            a.p_value
        );
        // Swapping the samples changes nothing two-sided.
        let s = wilcoxon_signed_rank(&B, &A).expect("test");
        assert_eq!(s.p_value, w.p_value);
    }

    #[test]
    fn wilcoxon_on_25_pairs_matches_scipy() {
        let x = [
            2.041, -2.556, 0.418, -0.568, -0.453, -0.216, -2.02, -0.232, -0.865, 3.323, 0.226,
            -0.353, -0.281, -0.668, -1.055, -0.391, 0.482, -0.239, 0.958, -0.2, 0.024, 1.546,
            0.545, -0.505, -0.183,
        ];
        let y = [
            2.881, -0.321, 0.448, -0.511, 0.85, -0.802, -2.012, 0.951, 0.015, 3.715, 1.196, -2.881,
            1.04, -1.328, -2.424, 0.186, 1.482, -0.383, 0.181, 0.126, 0.272, 3.251, 1.593, -0.011,
            1.229,
        ];
        // scipy.stats.wilcoxon(x, y): 83.0, 0.03180783987045288 (exact)
        let w = wilcoxon_signed_rank(&x, &y).expect("test");
        assert_eq!((w.statistic, w.method), (83.0, WilcoxonMethod::Exact));
        assert!(
            (w.p_value - 0.03180783987045288).abs() < 1e-12,
            "{}",
            w.p_value
        );
        // scipy.stats.wilcoxon(x, y, method="approx"): 0.032427612126453696
        let a = wilcoxon_signed_rank_by(&x, &y, WilcoxonMethod::Normal).expect("test");
        assert!(
            (a.p_value - 0.032427612126453696).abs() < 1e-6,
            "{}",
            a.p_value
        );
    }

    #[test]
    fn wilcoxon_with_ties_and_zeros_uses_the_corrected_normal_approximation() {
        let c = [3.0, 5.0, 2.0, 4.0, 4.0, 6.0, 1.0, 7.0, 2.0, 5.0, 3.0, 8.0];
        let d = [1.0, 5.0, 4.0, 2.0, 2.0, 3.0, 1.0, 4.0, 4.0, 2.0, 1.0, 5.0];
        // scipy.stats.wilcoxon(c, d, method="approx"): 7.0, 0.03128525339234868.
        // (scipy's method="auto" gives 0.04296875 here: it applies the exact
        // distribution despite the ties, where it does not hold.)
        let w = wilcoxon_signed_rank(&c, &d).expect("test");
        assert_eq!(w.method, WilcoxonMethod::Normal);
        assert_eq!((w.n_pairs, w.n_nonzero, w.statistic), (12, 10, 7.0));
        assert!(
            (w.p_value - 0.03128525339234868).abs() < 1e-6,
            "{}",
            w.p_value
        );
    }

    #[test]
    fn wilcoxon_edge_cases() {
        let same = wilcoxon_signed_rank(&[1.0, 2.0], &[1.0, 2.0]).expect("test");
        assert_eq!((same.n_nonzero, same.p_value), (0, 1.0));
        assert_eq!(
            wilcoxon_signed_rank(&[1.0], &[1.0, 2.0]),
            Err(StatsError::LengthMismatch(1, 2))
        );
        assert_eq!(
            wilcoxon_signed_rank(&[1.0, f64::NAN], &[1.0, 2.0]),
            Err(StatsError::NotFinite(1))
        );
        assert_eq!(mean_sd(&[1.0, 2.0, 3.0]), Some((2.0, 1.0)));
        assert_eq!(mean_sd(&[4.0]), Some((4.0, 0.0)));
        assert_eq!(mean_sd(&[]), None);
    }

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
