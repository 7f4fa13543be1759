//! Order statistics of measured samples (latencies, timings, errors): one
//! definition for every report, bench and test, so that a p99 printed by a
//! bench and one in `report.json` mean the same thing.
//!
//! Percentiles are nearest-rank on the sorted samples: the value at index
//! `round((n - 1) p)`. The median is the 0.5 percentile, the upper of the
//! two middle samples when `n` is even (a sample that was measured, never
//! an average of two).

/// The sample at fraction `p` (0 to 1) of `v`, nearest rank; NaN when `v`
/// is empty. Sorts `v` in place (NaN last).
pub fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    at(v, p)
}

/// The median of `v` ([`percentile`] at 0.5); NaN when empty.
pub fn median(v: &mut [f64]) -> f64 {
    percentile(v, 0.5)
}

/// The percentiles a latency is reported by.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
    pub n: usize,
}

impl Percentiles {
    /// Those of `samples` (not finite ones left out); `None` when none is finite.
    pub fn of(samples: &[f64]) -> Option<Percentiles> {
        let mut s: Vec<f64> = samples.iter().copied().filter(|x| x.is_finite()).collect();
        if s.is_empty() {
            return None;
        }
        s.sort_by(f64::total_cmp);
        Some(Percentiles { p50: at(&s, 0.5), p90: at(&s, 0.9), p99: at(&s, 0.99), max: at(&s, 1.0), n: s.len() })
    }
}

/// Median wall time, in ms, of `runs` calls of `f` after one call that
/// warms caches and buffers. The first error ends it.
pub fn median_ms<E>(runs: usize, mut f: impl FnMut() -> Result<(), E>) -> Result<f64, E> {
    f()?;
    median_ms_warm(runs, f)
}

/// [`median_ms`] without its warm-up run: for a caller that made one
/// already.
pub fn median_ms_warm<E>(runs: usize, mut f: impl FnMut() -> Result<(), E>) -> Result<f64, E> {
    let mut ms = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t = std::time::Instant::now();
        f()?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(&mut ms))
}

fn at(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p.clamp(0.0, 1.0)).round() as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank_and_the_median_is_a_measured_sample() {
        let mut v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        assert_eq!(percentile(&mut v, 0.0), 1.0);
        assert_eq!(percentile(&mut v, 0.99), 99.0);
        assert_eq!(percentile(&mut v, 1.0), 100.0);
        // Even count: the upper middle sample, not 50.5.
        assert_eq!(median(&mut v), 51.0);
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert!(median(&mut []).is_nan());
    }

    #[test]
    fn percentiles_leave_out_samples_that_are_not_finite() {
        let p = Percentiles::of(&[f64::NAN, 2.0, 1.0, f64::INFINITY, 3.0]).unwrap();
        assert_eq!((p.p50, p.max, p.n), (2.0, 3.0, 3));
        assert_eq!(Percentiles::of(&[f64::NAN]), None);
    }

    #[test]
    fn a_median_time_stops_at_the_first_error() {
        let mut calls = 0;
        let r: Result<f64, &str> = median_ms(5, || {
            calls += 1;
            if calls == 3 { Err("third") } else { Ok(()) }
        });
        assert_eq!((r, calls), (Err("third"), 3));
    }
}
