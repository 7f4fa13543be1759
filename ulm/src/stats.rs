//! Summary figures of a list of values, as every report states them.

use serde::Serialize;

/// Mean and standard deviation (population), largest value, count.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Summary {
    pub mean: f64,
    pub sd: f64,
    pub max: f64,
    pub n: usize,
}

pub fn summary(v: &[f64]) -> Option<Summary> {
    if v.is_empty() {
        return None;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    Some(Summary { mean, sd, max: v.iter().cloned().fold(f64::MIN, f64::max), n: v.len() })
}

/// Root mean square, mean (bias) and largest magnitude of errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ErrorSummary {
    pub rms: f64,
    pub bias: f64,
    pub max_abs: f64,
    pub n: usize,
}

pub fn errors(e: &[f64]) -> Option<ErrorSummary> {
    if e.is_empty() {
        return None;
    }
    let n = e.len() as f64;
    Some(ErrorSummary {
        rms: (e.iter().map(|x| x * x).sum::<f64>() / n).sqrt(),
        bias: e.iter().sum::<f64>() / n,
        max_abs: e.iter().fold(0f64, |m, x| m.max(x.abs())),
        n: e.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summaries_of_known_values() {
        let s = summary(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert_eq!((s.mean, s.max, s.n), (2.5, 4.0, 4));
        assert!((s.sd - 1.25f64.sqrt()).abs() < 1e-12);
        let e = errors(&[0.1, -0.1, 0.3]).unwrap();
        assert!((e.rms - (0.11f64 / 3.0).sqrt()).abs() < 1e-12 && (e.bias - 0.1).abs() < 1e-12 && e.max_abs == 0.3);
        assert!(summary(&[]).is_none() && errors(&[]).is_none());
    }
}
