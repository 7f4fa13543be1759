//! Localisations against the truth, with PALA's definitions (Heiles et al.
//! 2022): a localisation and a true bubble pair up when within lambda/2
//! (each used once, closest pairs first); a pair within lambda/4 is a true
//! positive; unpaired or farther localisations are false positives, true
//! bubbles without a true positive are false negatives. Jaccard = TP / (TP
//! \+ FP + FN), precision = TP / (TP + FP), recall = TP / (TP + FN); the
//! RMSE is over the true positives.
//!
//! Only a [`Zone`] is scored (where a bubble can be localised: clear of the
//! volume's faces by the localiser's window), and alike on both sides: a
//! true bubble outside it is not missed, a localisation outside it is not
//! false, and a localisation inside it of a true bubble just outside it is
//! neither (it is paired with all the true bubbles near the zone).
//!
//! Scores are also split by crowding ([`Scores`]): a true bubble is
//! crowded when another lies within the crowding ellipsoid around it (see
//! [`crate::bubbles::crowding_mm`]); a localisation belongs to the class of
//! its nearest true bubble within that ellipsoid (isolated without one). A
//! neighbour that close moves the bubble's peak in the image whatever the
//! localiser (see `docs/BENCHMARKS.md`): the split separates most of what
//! the concentration costs from what the localiser does. It needs the
//! truth, so a real recording has no such split.

use serde::{Deserialize, Serialize};

/// Counts and squared errors, summable over frames.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Score {
    pub tp: usize,
    pub fp: usize,
    #[serde(rename = "fn")]
    pub fn_: usize,
    /// Sum over true positives of the squared error, per axis, mm^2.
    pub squared_error_mm2: [f64; 3],
}

impl Score {
    pub fn add(&mut self, o: &Score) {
        self.tp += o.tp;
        self.fp += o.fp;
        self.fn_ += o.fn_;
        for a in 0..3 {
            self.squared_error_mm2[a] += o.squared_error_mm2[a];
        }
    }

    pub fn jaccard(&self) -> f64 {
        self.tp as f64 / (self.tp + self.fp + self.fn_).max(1) as f64
    }

    pub fn precision(&self) -> f64 {
        self.tp as f64 / (self.tp + self.fp).max(1) as f64
    }

    pub fn recall(&self) -> f64 {
        self.tp as f64 / (self.tp + self.fn_).max(1) as f64
    }

    /// 3-D RMSE over the true positives, mm (NaN without any).
    pub fn rmse_mm(&self) -> f64 {
        if self.tp == 0 {
            return f64::NAN;
        }
        (self.squared_error_mm2.iter().sum::<f64>() / self.tp as f64).sqrt()
    }

    pub fn rmse_axes_mm(&self) -> [f64; 3] {
        self.squared_error_mm2.map(|s| if self.tp == 0 { f64::NAN } else { (s / self.tp as f64).sqrt() })
    }
}

/// `scores.csv`: per frame, the localisations, the true bubbles in the
/// zone, the scores and the crowded part of them.
pub const CSV_COLUMNS: &str = "frame,found,truth,tp,fp,fn,crowded_tp,crowded_fp,crowded_fn";

/// One frame's or many frames' scores, split by crowding (see the module).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    pub isolated: Score,
    pub crowded: Score,
}

impl Scores {
    pub fn add(&mut self, o: &Scores) {
        self.isolated.add(&o.isolated);
        self.crowded.add(&o.crowded);
    }

    fn class(&mut self, crowded: bool) -> &mut Score {
        if crowded { &mut self.crowded } else { &mut self.isolated }
    }

    /// `scores.csv`'s score fields (see [`CSV_COLUMNS`]); blank without
    /// truth.
    pub fn csv(scores: Option<&Scores>) -> String {
        match scores {
            Some(s) => {
                let (a, c) = (s.all(), s.crowded);
                format!("{},{},{},{},{},{},{}", a.tp + a.fn_, a.tp, a.fp, a.fn_, c.tp, c.fp, c.fn_)
            }
            None => ",,,,,,".into(),
        }
    }

    /// The figures of the whole, of the crowded class and of the isolated
    /// one (see [`Figures::of_class`]), as the reports give them.
    pub fn figures(&self) -> (Figures, Option<Figures>, Option<Figures>) {
        (Figures::of(self.all()), Figures::of_class(self.crowded), Figures::of_class(self.isolated))
    }

    /// Both classes together.
    pub fn all(&self) -> Score {
        let mut s = self.isolated;
        s.add(&self.crowded);
        s
    }
}

/// A score and its figures, as reports show them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Figures {
    pub score: Score,
    /// 3-D, over the true positives (None without any).
    pub rmse_um: Option<f64>,
    pub rmse_axes_um: Option<[f64; 3]>,
    pub precision: f64,
    pub recall: f64,
    pub jaccard: f64,
}

impl Figures {
    /// None for a class with nothing in it (no figures of nothing).
    pub fn of_class(score: Score) -> Option<Figures> {
        (score.tp + score.fp + score.fn_ > 0).then(|| Figures::of(score))
    }

    pub fn of(score: Score) -> Figures {
        let some = score.tp > 0;
        Figures {
            score,
            rmse_um: some.then(|| 1e3 * score.rmse_mm()),
            rmse_axes_um: some.then(|| score.rmse_axes_mm().map(|v| 1e3 * v)),
            precision: score.precision(),
            recall: score.recall(),
            jaccard: score.jaccard(),
        }
    }
}

/// The box that is scored, mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Zone {
    pub lo_mm: [f64; 3],
    pub hi_mm: [f64; 3],
}

impl Zone {
    pub fn contains(&self, p: &[f64; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.lo_mm[a] && p[a] <= self.hi_mm[a])
    }

    /// Grown by `mm` on every side.
    pub fn grown(&self, mm: f64) -> Zone {
        Zone { lo_mm: self.lo_mm.map(|v| v - mm), hi_mm: self.hi_mm.map(|v| v + mm) }
    }
}

/// How far the true bubbles given to [`score`] must reach beyond the zone,
/// mm: to pair with (lambda/2), to give a localisation in the zone its
/// nearest true bubble within the crowding ellipsoid, and to tell whether
/// that one is crowded (one ellipsoid more).
pub fn truth_reach_mm(lambda_mm: f64, crowding_mm: [f64; 3]) -> f64 {
    let widest = crowding_mm.iter().copied().fold(0.0, f64::max);
    (0.5 * lambda_mm).max(widest) + widest
}

/// Scores one frame's localisations against its true bubbles, inside
/// `zone`; `truth` must hold all those within [`truth_reach_mm`] of it.
/// `crowding_mm`: the crowding ellipsoid's semi-axes.
pub fn score(found: &[[f64; 3]], truth: &[[f64; 3]], lambda_mm: f64, zone: &Zone, crowding_mm: [f64; 3]) -> Scores {
    let d2 = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>();
    // Squared distance in crowding ellipsoids: within one at most 1.
    let e2 = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|k| ((a[k] - b[k]) / crowding_mm[k]).powi(2)).sum::<f64>();
    let crowded: Vec<bool> = truth.iter().enumerate().map(|(j, t)| truth.iter().enumerate().any(|(k, o)| k != j && e2(t, o) <= 1.0)).collect();
    let crowded_found: Vec<bool> = found
        .iter()
        .map(|f| {
            truth.iter().enumerate().map(|(j, t)| (e2(f, t), j)).filter(|(d, _)| *d <= 1.0).min_by(|a, b| a.0.total_cmp(&b.0)).is_some_and(|(_, j)| crowded[j])
        })
        .collect();
    let pair_max = (0.5 * lambda_mm).powi(2);
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (i, f) in found.iter().enumerate() {
        for (j, t) in truth.iter().enumerate() {
            let d = d2(f, t);
            if d <= pair_max {
                pairs.push((d, i, j));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    // A localisation's outcome: false unless it pairs within lambda/4.
    let (mut used_f, mut used_t) = (vec![false; found.len()], vec![false; truth.len()]);
    let (mut near_f, mut hit_t) = (vec![false; found.len()], vec![false; truth.len()]);
    let mut s = Scores::default();
    for (d, i, j) in pairs {
        if used_f[i] || used_t[j] {
            continue;
        }
        used_f[i] = true;
        used_t[j] = true;
        if d <= (0.25 * lambda_mm).powi(2) {
            near_f[i] = true;
            hit_t[j] = true;
            if zone.contains(&truth[j]) {
                let c = s.class(crowded[j]);
                c.tp += 1;
                for a in 0..3 {
                    c.squared_error_mm2[a] += (found[i][a] - truth[j][a]).powi(2);
                }
            }
        }
    }
    for i in (0..found.len()).filter(|&i| !near_f[i] && zone.contains(&found[i])) {
        s.class(crowded_found[i]).fp += 1;
    }
    for j in (0..truth.len()).filter(|&j| !hit_t[j] && zone.contains(&truth[j])) {
        s.class(crowded[j]).fn_ += 1;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_within_a_quarter_wavelength_are_true_positives() {
        let lambda = 0.2;
        let truth = [[0.0, 0.0, 25.0], [1.0, 0.0, 25.0], [2.0, 0.0, 25.0]];
        // One close, one between lambda/4 and lambda/2 (paired, not a TP),
        // one far off, one spurious.
        let found = [[0.01, 0.0, 25.0], [1.07, 0.0, 25.0], [2.5, 0.0, 25.0], [5.0, 5.0, 25.0]];
        let everywhere = Zone { lo_mm: [-10.0; 3], hi_mm: [10.0, 10.0, 30.0] };
        let s = score(&found, &truth, lambda, &everywhere, [0.5; 3]).all();
        assert_eq!((s.tp, s.fp, s.fn_), (1, 3, 2));
        assert!((s.rmse_mm() - 0.01).abs() < 1e-12);
        assert!((s.jaccard() - 1.0 / 6.0).abs() < 1e-12);
        let mut all = s;
        all.add(&score(&truth, &truth, lambda, &everywhere, [0.5; 3]).all());
        assert_eq!((all.tp, all.precision(), all.recall()), (4, 4.0 / 7.0, 4.0 / 6.0));
        assert!(score(&[], &[], lambda, &everywhere, [0.5; 3]).all().rmse_mm().is_nan());
        // The zone's face at x = 0.99 runs between the second true bubble
        // (outside) and its localisation (inside): neither found nor
        // missed; the third true bubble and the spurious localisation are
        // outside, not counted.
        let zone = Zone { lo_mm: [-1.0, -1.0, 24.0], hi_mm: [0.99, 1.0, 26.0] };
        let close = [[0.01, 0.0, 25.0], [0.97, 0.0, 25.0], [2.5, 0.0, 25.0], [5.0, 5.0, 25.0]];
        let s = score(&close, &truth, lambda, &zone, [0.5; 3]).all();
        assert_eq!((s.tp, s.fp, s.fn_), (1, 0, 0));
        // Both inside: found; a localisation inside far from any: false.
        let s = score(&[close[0], close[1], [0.5, 0.5, 25.0]], &[[0.0, 0.0, 25.0], [0.95, 0.0, 25.0]], lambda, &zone, [0.5; 3]).all();
        assert_eq!((s.tp, s.fp, s.fn_), (2, 1, 0));
    }

    #[test]
    fn bubbles_with_a_neighbour_within_the_crowding_distance_are_scored_apart() {
        let lambda = 0.2;
        let everywhere = Zone { lo_mm: [-10.0; 3], hi_mm: [10.0, 10.0, 30.0] };
        // Two bubbles 0.3 mm apart (crowded within 0.6 mm laterally), one
        // 2 mm away.
        let truth = [[0.0, 0.0, 25.0], [0.3, 0.0, 25.0], [2.0, 0.0, 25.0]];
        // One localisation between the pair (near neither), one on the
        // lone bubble, one spurious far from all.
        let found = [[0.15, 0.0, 25.0], [2.01, 0.0, 25.0], [5.0, 5.0, 25.0]];
        let s = score(&found, &truth, lambda, &everywhere, [0.6, 0.6, 0.2]);
        assert_eq!((s.crowded.tp, s.crowded.fp, s.crowded.fn_), (0, 1, 2));
        assert_eq!((s.isolated.tp, s.isolated.fp, s.isolated.fn_), (1, 1, 0));
        assert_eq!(s.all().jaccard(), 1.0 / 5.0);
        // A crowding ellipsoid shorter than the pair's 0.3 mm makes nobody
        // crowded.
        let s = score(&found, &truth, lambda, &everywhere, [0.25, 0.25, 0.2]);
        assert_eq!((s.crowded.tp + s.crowded.fp + s.crowded.fn_), 0);
        assert_eq!((s.isolated.tp, s.isolated.fp, s.isolated.fn_), (1, 2, 2));
        assert!(Figures::of_class(s.crowded).is_none() && Figures::of_class(s.isolated).is_some());
        // The same pair 0.3 mm apart in depth, where the ellipsoid is
        // 0.2 mm: resolved, not crowded.
        let stacked = [[0.0, 0.0, 25.0], [0.0, 0.0, 25.3]];
        let s = score(&stacked, &stacked, lambda, &everywhere, [0.6, 0.6, 0.2]);
        assert_eq!((s.isolated.tp, s.crowded.tp), (2, 0));
        // At the zone's face: a false localisation just inside takes the
        // class of its nearest true bubble just outside, crowded by a
        // second one farther out; both must be among those given.
        let zone = Zone { lo_mm: [-1.0, -1.0, 24.0], hi_mm: [1.0, 1.0, 26.0] };
        let outside = [[1.3, 0.0, 25.0], [1.8, 0.0, 25.0]];
        assert!(truth_reach_mm(lambda, [0.6, 0.6, 0.2]) >= 0.8 + 0.5 * lambda);
        let s = score(&[[0.95, 0.0, 25.0]], &outside, lambda, &zone, [0.6, 0.6, 0.2]);
        assert_eq!((s.crowded.fp, s.isolated.fp, s.all().fn_), (1, 0, 0));
    }
}
