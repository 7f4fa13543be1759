//! Bubble tracks: frame-to-frame assignment with a motion model and a
//! speed gate.
//!
//! Each open track predicts where its bubble is now from its last two
//! points (constant velocity; a new track predicts it has not moved). A
//! localisation may continue a track if it lies within the gate: the
//! distance the fastest allowed bubble covers since the track's last point,
//! plus the localisation's own uncertainty. Pairs are taken closest first,
//! each localisation and track once; what is left starts new tracks. A
//! track not continued for more than `max_gap_frames` frames closes, and
//! closed tracks shorter than `min_points` are dropped (the paper: 4).
//! Closed tracks are handed out as they close, so a whole recording is
//! tracked in memory bounded by the bubbles in view.
//!
//! [`Track::smoothed`] then places each point by a straight-line fit
//! through its neighbours in time (and fills the frames a track skipped):
//! a bubble's localisations err independently frame to frame (the noise
//! differs), its path over a few frames is nearly straight, so the fit
//! takes most of the error off (PALA smooths its tracks too).

#[derive(Debug, Clone, Copy)]
pub struct TrackParams {
    /// Points in each straight-line fit of [`Track::smoothed`] (1: none).
    pub smooth_points: usize,
    /// Fastest bubble followed, mm/s.
    pub max_speed_mm_s: f64,
    /// Added to the gate: the localisation's uncertainty, mm.
    pub gate_floor_mm: f64,
    pub max_gap_frames: u64,
    pub min_points: usize,
}

impl Default for TrackParams {
    fn default() -> Self {
        TrackParams { smooth_points: 7, max_speed_mm_s: 20.0, gate_floor_mm: 0.05, max_gap_frames: 1, min_points: 4 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    pub frame: u64,
    /// The tracker's count of frames at this point (see [`Track::last_push`]).
    pub push: u64,
    pub t_s: f64,
    pub mm: [f64; 3],
    /// What the caller tagged the localisation with (the true bubble it
    /// pairs with, to judge the track).
    pub label: Option<u64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    pub id: u64,
    pub points: Vec<Point>,
    /// The push (the tracker's count of frames) of the last point: gaps are
    /// counted in frames given, so every n-th frame links as every frame.
    pub last_push: u64,
}

impl Track {
    /// The track with each point placed by a least-squares line (position
    /// against time) through the `window` points nearest it in time, and a
    /// point added at each frame it skipped where `time_of(push)` gives
    /// that frame's number and time (None: not a frame to fill, such as one
    /// gated out). Added points carry no label.
    pub fn smoothed(&self, window: usize, time_of: impl Fn(u64) -> Option<(u64, f64)>) -> Track {
        let pts = &self.points;
        let window = window.clamp(1, pts.len());
        let mut out = Vec::with_capacity(pts.len());
        let mut next = 0;
        for push in pts[0].push..=pts[pts.len() - 1].push {
            let (frame, t_s, label) = if pts[next].push == push {
                next += 1;
                (pts[next - 1].frame, pts[next - 1].t_s, pts[next - 1].label)
            } else {
                match time_of(push) {
                    Some((frame, t_s)) => (frame, t_s, None),
                    None => continue,
                }
            };
            // The window: `window` consecutive points, as centred on the
            // time as the track's ends allow.
            let at = pts.partition_point(|p| p.t_s < t_s);
            let first = at.saturating_sub(window / 2).min(pts.len() - window);
            out.push(Point { frame, push, t_s, mm: line_fit(&pts[first..first + window], t_s), label });
        }
        Track { id: self.id, points: out, last_push: self.last_push }
    }

    /// Mean speed over the track, mm/s.
    pub fn speed_mm_s(&self) -> f64 {
        let (a, b) = (self.points[0], self.points[self.points.len() - 1]);
        let path: f64 = self.points.windows(2).map(|w| distance(&w[0].mm, &w[1].mm)).sum();
        if b.t_s > a.t_s { path / (b.t_s - a.t_s) } else { 0.0 }
    }
}

/// The least-squares line through `pts` (position against time), at `t_s`
/// (one point, or all at one time: their mean).
fn line_fit(pts: &[Point], t_s: f64) -> [f64; 3] {
    let n = pts.len() as f64;
    let t_mean = pts.iter().map(|p| p.t_s).sum::<f64>() / n;
    let stt: f64 = pts.iter().map(|p| (p.t_s - t_mean).powi(2)).sum();
    [0, 1, 2].map(|a| {
        let mean = pts.iter().map(|p| p.mm[a]).sum::<f64>() / n;
        let slope = if stt > 0.0 { pts.iter().map(|p| (p.t_s - t_mean) * (p.mm[a] - mean)).sum::<f64>() / stt } else { 0.0 };
        mean + slope * (t_s - t_mean)
    })
}

/// Euclidean distance, mm.
pub fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

pub struct Tracker {
    params: TrackParams,
    open: Vec<Track>,
    closed: Vec<Track>,
    next_id: u64,
    pushes: u64,
    /// Tracks dropped for being short.
    dropped: usize,
}

impl Tracker {
    pub fn new(params: TrackParams) -> Tracker {
        Tracker { params, open: Vec::new(), closed: Vec::new(), next_id: 0, pushes: 0, dropped: 0 }
    }

    /// Adds one frame's localisations (frames in increasing order), each
    /// with a label (`labels` empty: none).
    pub fn push(&mut self, frame: u64, t_s: f64, found: &[[f64; 3]], labels: &[Option<u64>]) {
        let push = self.pushes;
        self.pushes += 1;
        let label = |i: usize| labels.get(i).copied().flatten();
        // Close what the gap allows no more.
        let (keep, close): (Vec<Track>, Vec<Track>) =
            std::mem::take(&mut self.open).into_iter().partition(|t| push - t.last_push <= self.params.max_gap_frames + 1);
        self.open = keep;
        for t in close {
            self.close(t);
        }
        let mut pairs = Vec::new();
        for (ti, t) in self.open.iter().enumerate() {
            let last = t.points[t.points.len() - 1];
            let dt = t_s - last.t_s;
            let predicted = match t.points.len() {
                1 => last.mm,
                n => {
                    let prev = t.points[n - 2];
                    let span = last.t_s - prev.t_s;
                    [0, 1, 2].map(|a| if span > 0.0 { last.mm[a] + (last.mm[a] - prev.mm[a]) / span * dt } else { last.mm[a] })
                }
            };
            let gate = self.params.max_speed_mm_s * dt.max(0.0) + self.params.gate_floor_mm;
            for (fi, f) in found.iter().enumerate() {
                // Gated on both the prediction and the last position: the
                // speed limit holds whatever the model says.
                let (d, step) = (distance(&predicted, f), distance(&last.mm, f));
                if d <= gate && step <= gate {
                    pairs.push((d, ti, fi));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (mut used_t, mut used_f) = (vec![false; self.open.len()], vec![false; found.len()]);
        for (_, ti, fi) in pairs {
            if used_t[ti] || used_f[fi] {
                continue;
            }
            used_t[ti] = true;
            used_f[fi] = true;
            self.open[ti].points.push(Point { frame, push, t_s, mm: found[fi], label: label(fi) });
            self.open[ti].last_push = push;
        }
        for (fi, f) in found.iter().enumerate() {
            if !used_f[fi] {
                self.open.push(Track { id: self.next_id, points: vec![Point { frame, push, t_s, mm: *f, label: label(fi) }], last_push: push });
                self.next_id += 1;
            }
        }
    }

    fn close(&mut self, t: Track) {
        if t.points.len() >= self.params.min_points {
            self.closed.push(t);
        } else {
            self.dropped += 1;
        }
    }

    /// The first push of the oldest open track: every frame before it is
    /// in closed tracks only (None: no track open).
    pub fn oldest_open_push(&self) -> Option<u64> {
        self.open.iter().map(|t| t.points[0].push).min()
    }

    /// Frames pushed so far.
    pub fn pushes(&self) -> u64 {
        self.pushes
    }

    /// The tracks closed so far (each handed out once).
    pub fn take_closed(&mut self) -> Vec<Track> {
        std::mem::take(&mut self.closed)
    }

    /// Closes every open track; the rest of the closed ones.
    pub fn finish(mut self) -> (Vec<Track>, usize) {
        for t in std::mem::take(&mut self.open) {
            self.close(t);
        }
        (self.closed, self.dropped)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_crossing_bubbles_keep_their_tracks_and_noise_is_dropped() {
        let mut tr = Tracker::new(TrackParams { max_speed_mm_s: 5.0, ..TrackParams::default() });
        let dt = 1.0 / 85.0;
        for k in 0..40u64 {
            let t = k as f64 * dt;
            // 5.1 mm/s along x and along y, crossing at frame 20 0.05 mm apart.
            let mut f = vec![[-0.06 * 20.0 + 0.06 * k as f64, 0.0, 25.0], [0.0, -1.2 + 0.06 * k as f64, 25.05]];
            // A lone false detection now and then.
            if k % 10 == 3 {
                f.push([3.0, 3.0, 25.0 + k as f64 * 0.01]);
            }
            tr.push(k, t, &f, &[]);
        }
        let (tracks, dropped) = tr.finish();
        assert_eq!(tracks.len(), 2, "{tracks:?}");
        assert!(tracks.iter().all(|t| t.points.len() == 40));
        // Each kept one direction through the crossing.
        for t in &tracks {
            let (a, b) = (t.points[0].mm, t.points[39].mm);
            assert!((b[0] - a[0]).abs() < 1e-9 || (b[1] - a[1]).abs() < 1e-9, "{a:?} -> {b:?}");
            assert!((t.speed_mm_s() - 0.06 * 85.0).abs() < 1e-6);
        }
        assert_eq!(dropped, 4);
    }

    #[test]
    fn smoothing_takes_off_independent_errors_keeps_a_straight_path_and_fills_gaps() {
        // 3 mm/s along x, 0.025 mm of error on each axis, frame 12 missed.
        let dt = 1.0 / 85.0;
        let true_at = |k: u64| [-0.5 + 3.0 * k as f64 * dt, 0.2 - 1.0 * k as f64 * dt, 27.0];
        let mut x = 7u32;
        let mut noise = || {
            x = x.wrapping_mul(1664525).wrapping_add(1013904223);
            0.025 * 3f64.sqrt() * (2.0 * (x >> 8) as f64 / (1 << 24) as f64 - 1.0)
        };
        let points: Vec<Point> = (0..30u64)
            .filter(|&k| k != 12)
            .map(|k| {
                let t = true_at(k);
                Point { frame: 100 + 2 * k, push: k, t_s: k as f64 * dt, mm: [t[0] + noise(), t[1] + noise(), t[2] + noise()], label: Some(1) }
            })
            .collect();
        let track = Track { id: 3, last_push: 29, points };
        let rms = |t: &Track| (t.points.iter().map(|p| distance(&p.mm, &true_at(p.push)).powi(2)).sum::<f64>() / t.points.len() as f64).sqrt();
        let smooth = track.smoothed(7, |push| Some((100 + 2 * push, push as f64 * dt)));
        assert_eq!(smooth.points.len(), 30);
        let filled = smooth.points[12];
        assert_eq!((filled.frame, filled.label), (124, None));
        assert!(distance(&filled.mm, &true_at(12)) < 0.03, "{filled:?}");
        // A 7-point line leaves at most about 0.46 of the error's variance.
        assert!(rms(&smooth) < 0.65 * rms(&track), "{} -> {}", rms(&track), rms(&smooth));
        // Without the gap's time: not filled; a window of 1 changes nothing.
        assert_eq!(track.smoothed(7, |_| None).points.len(), 29);
        assert_eq!(track.smoothed(1, |_| None).points, track.points);
        // A straight path without error stays where it is.
        let exact =
            Track { id: 0, last_push: 9, points: (0..10u64).map(|k| Point { frame: k, push: k, t_s: k as f64 * dt, mm: true_at(k), label: None }).collect() };
        for (a, b) in exact.smoothed(7, |_| None).points.iter().zip(&exact.points) {
            assert!(distance(&a.mm, &b.mm) < 1e-12);
        }
    }
}
