//! The quantiles the evaluation, the report and the benchmarks print: one rule, written once.
//!
//! The nearest-rank rule on the sorted values, index round((n − 1)·q): no interpolation, so a
//! printed median or p95 is always one of the measured values.

/// The q-quantile (0 ≤ q ≤ 1) of values sorted ascending; `None` when there are none.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let last = sorted.len() - 1;
    Some(sorted[((last as f64 * q.clamp(0.0, 1.0)).round() as usize).min(last)])
}

/// Sorts `v` ascending (NaN last) and returns its q-quantile; `None` when it is empty.
pub fn quantile(v: &mut [f64], q: f64) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    quantile_sorted(v, q)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_quantiles() {
        let mut v = vec![5.0, 1.0, 4.0, 2.0, 3.0];
        assert_eq!(quantile(&mut v, 0.5), Some(3.0));
        assert_eq!(v, [1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(quantile_sorted(&v, 0.0), Some(1.0));
        assert_eq!(quantile_sorted(&v, 1.0), Some(5.0));
        // Index round(4 · 0.9) = round(3.6) = 4; round(4 · 0.6) = round(2.4) = 2.
        assert_eq!(quantile_sorted(&v, 0.9), Some(5.0));
        assert_eq!(quantile_sorted(&v, 0.6), Some(3.0));
        assert_eq!(quantile_sorted(&[], 0.5), None);
        assert_eq!(quantile_sorted(&[7.0], 0.99), Some(7.0));
    }
}
