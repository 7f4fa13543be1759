//! The chain from a recording to super-resolution maps, in two steps.
//!
//! [`process`]: every selected frame, in chunks ([`crate::chunks`]): the
//! tissue's motion against the first frame ([`crate::motion`]), the
//! contrast volume (AM through CoV at 0.1 mm) formed on the region carried
//! along by that motion (Lagrangian: each voxel is beamformed where its
//! reference position has moved, to the nearest voxel, and the rest of the
//! motion is taken off the localisations exactly, so no reconstructed
//! volume is ever interpolated), denoised, its bubbles localised with the
//! recording's PSF and scored against the truth. Chunks are independent
//! (each starts its motion cold), so they run in parallel (`jobs`), resume
//! after an interruption, and split across machines ([`Shard`]).
//!
//! [`finish`]: the chunks of one or more output folders (shards), in frame
//! order, linked into tracks ([`crate::tracks`]) in the reference frame,
//! drawn into density and speed maps ([`crate::maps`]), the resolution by
//! Fourier shell correlation of the even and odd tracks' maps
//! ([`crate::fsc`]), and the temporal averages (mean B-mode, power
//! Doppler). Shards merged give exactly what one run gives: the same
//! chunks, read in the same order. Memory holds one chunk, the tracks in
//! view and the maps, not the recording.

use crate::UlmError;
use crate::bubbles;
use crate::chunks::{CHUNK_FORMAT, Chunk, FrameRecord, Localisation, RunIdentity, Shard, Store};
use crate::fsc::{Fsc, fsc};
use crate::localise::{Psf, denoise, localise};
use crate::maps::Maps;
use crate::motion::{FrameMotion, Motion, MotionParams, Site};
use crate::plans::ShiftedPlans;
use crate::score::{Figures, Scores, Zone, score, truth_reach_mm};
use crate::tracks::{Track, TrackParams, Tracker, distance};

/// A volume a chunk adds to the sums, by name.
type NamedVolume = (&'static str, formats::Volume);
use crate::true_tracks::TrueTracks;
use crate::truth::{BubbleTruth, TrueBubble, Truth};
use acquire::recording::Recording;
use beamform::{BeamformParams, Contrast};
use serde::Serialize;
use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use wire::Grid;

#[derive(Debug, Clone)]
pub struct ReconstructParams {
    pub localise: bubbles::LocaliseParams,
    pub motion: MotionParams,
    /// Selected frames per chunk.
    pub chunk_frames: usize,
    /// Chunks processed at once (each with its own plans).
    pub jobs: usize,
    /// The mean B-mode of the region averages every n-th selected frame.
    pub bmode_every: usize,
}

impl Default for ReconstructParams {
    fn default() -> Self {
        ReconstructParams { localise: bubbles::LocaliseParams::default(), motion: MotionParams::default(), chunk_frames: 64, jobs: 1, bmode_every: 8 }
    }
}

impl ReconstructParams {
    /// What can be judged without the recording.
    pub fn check(&self) -> Result<(), UlmError> {
        let l = &self.localise;
        if l.every == 0 || self.chunk_frames == 0 || self.jobs == 0 || self.bmode_every == 0 {
            return Err(UlmError::Input(format!(
                "--every ({}), --chunk-frames ({}), --jobs ({}) and --bmode-every ({}) must be at least 1",
                l.every, self.chunk_frames, self.jobs, self.bmode_every
            )));
        }
        if self.motion.from_truth && !self.motion.enabled {
            return Err(UlmError::Input("--motion-from-truth places the maps by the true motion: leave out --no-motion-correction".into()));
        }
        Ok(())
    }
}

/// What a [`process`] call did.
#[derive(Debug, Clone, Serialize)]
pub struct Processed {
    pub shard: String,
    pub chunks_total: usize,
    pub chunks_of_shard: usize,
    pub chunks_computed: usize,
    /// Already complete in the output folder (an earlier, interrupted run).
    pub chunks_reused: usize,
    pub frames_computed: usize,
    pub seconds: f64,
    pub frames_per_s: f64,
    /// Where the computed frames' time went, ms a frame (each step's
    /// wall time in its worker; with `jobs` > 1 the workers' add up).
    pub timings_ms_per_frame: Timings,
}

/// Time spent per step of [`process`]: seconds summed over frames (or
/// their share, as ms a frame, in [`Processed`]).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Timings {
    /// Reading the frame from the recording and checking its CRC.
    pub read: f64,
    /// The tissue's motion: the motion site's volume and its registration.
    pub motion: f64,
    /// The mean B-mode's volumes (every `bmode_every`-th frame).
    pub bmode: f64,
    /// Beamforming the contrast volume on the moved region.
    pub contrast: f64,
    pub denoise: f64,
    /// Localising the bubbles and adding the power Doppler's sum.
    pub localise: f64,
    /// Scoring against the truth, where there is one.
    pub score: f64,
    /// Writing the chunks.
    pub store: f64,
}

impl Timings {
    fn add(&mut self, o: &Timings) {
        for (a, b) in self.steps_mut().into_iter().zip(o.steps()) {
            *a += b;
        }
    }

    fn steps(&self) -> [f64; 8] {
        [self.read, self.motion, self.bmode, self.contrast, self.denoise, self.localise, self.score, self.store]
    }

    fn steps_mut(&mut self) -> [&mut f64; 8] {
        [&mut self.read, &mut self.motion, &mut self.bmode, &mut self.contrast, &mut self.denoise, &mut self.localise, &mut self.score, &mut self.store]
    }

    /// Seconds over `frames` frames as ms a frame.
    fn per_frame_ms(&self, frames: usize) -> Timings {
        let mut t = *self;
        for v in t.steps_mut() {
            *v *= 1e3 / frames.max(1) as f64;
        }
        t
    }
}

/// Runs `f`, adding its wall time to `into` (seconds).
fn timed<T>(into: &mut f64, f: impl FnOnce() -> T) -> T {
    let t = std::time::Instant::now();
    let r = f();
    *into += t.elapsed().as_secs_f64();
    r
}

/// Everything a chunk's worker needs that does not change.
struct Setup<'a> {
    rec: &'a Recording,
    truth: Option<&'a BubbleTruth>,
    /// The landmark's true position per frame, and at the reference frame.
    motion_truth: Option<(&'a Truth, [f64; 3])>,
    params: &'a ReconstructParams,
    das: BeamformParams,
    region: Grid,
    motion_site: Option<Site>,
    psf: Psf,
    reference_frame: usize,
    wavelength_mm: f64,
}

/// The record's identity for `run.json`: what changes a result.
fn identity(rec: &Recording, params: &ReconstructParams, region: &Grid, motion: Option<&Grid>, chunks: usize, has_truth: bool) -> RunIdentity {
    let l = &params.localise;
    let sequence = serde_json::to_string(&rec.sequence).expect("serialises");
    RunIdentity {
        recording: serde_json::json!({
            "frames": rec.len(),
            "first_frame": rec.frames.first().map(|e| e.frame),
            "last_frame": rec.frames.last().map(|e| e.frame),
            "sequence_crc32": crc32fast::hash(sequence.as_bytes()),
        }),
        params: serde_json::json!({
            "chunk_format": CHUNK_FORMAT,
            "voxel_mm": l.voxel_mm,
            "envelope_fwhm_mm": l.envelope_fwhm_mm,
            "beamformer": l.beamformer,
            "localiser": l.localiser.name(),
            "min_ncc": l.min_ncc,
            "denoise": [l.denoise.noise_peak_factor, l.denoise.local_factor, l.denoise.window as f32],
            "psf_frames": l.psf_frames,
            "psf_half": l.psf_half,
            "frames": l.frames.as_ref().map(|r| [r.start, r.end]),
            "every": l.every,
            "motion": params.motion,
            "bmode_every": params.bmode_every,
        }),
        chunks,
        chunk_frames: params.chunk_frames,
        region: *region,
        motion: motion.copied(),
        has_truth,
        wavelength_mm: rec.sequence.wavelength_mm(),
    }
}

/// Processes the chunks of `shard` not already complete in `out`;
/// `progress(done, total)` counts frames.
pub fn process(
    rec: &Recording,
    truth: Option<&BubbleTruth>,
    motion_truth: Option<&Truth>,
    params: &ReconstructParams,
    out: &Path,
    shard: Shard,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Processed, UlmError> {
    let started = std::time::Instant::now();
    let l = &params.localise;
    bubbles::require_amplitude_modulation(rec)?;
    params.check()?;
    let region = bubbles::region_grid(rec, l)?;
    let selected = crate::select_frames(rec, l.frames.as_ref(), l.every);
    let reference_frame = *selected
        .iter()
        .find(|&&i| rec.check(i))
        .ok_or_else(|| UlmError::Input(format!("no frames to reconstruct: {} selected, none with a good checksum", selected.len())))?;
    let chunks: Vec<&[usize]> = selected.chunks(params.chunk_frames).collect();
    let threads =
        if l.threads == 0 && params.jobs > 1 { (std::thread::available_parallelism().map_or(1, |n| n.get()) / params.jobs).max(1) } else { l.threads };
    let das = BeamformParams {
        contrast: Contrast::AmplitudeModulation,
        beamformer: l.beamformer,
        envelope_fwhm_mm: l.envelope_fwhm_mm,
        threads,
        device: l.device,
        ..BeamformParams::default()
    };
    // The landmark's truth, and where it was at the reference frame.
    let motion_truth = motion_truth.and_then(|t| t.frames.get(&rec.frames[reference_frame].frame).map(|r| (t, r.target_probe_mm)));
    if params.motion.from_truth && !(params.motion.enabled && motion_truth.is_some()) {
        return Err(UlmError::Input(
            "--motion-from-truth needs motion correction on and the simulator's truth of the landmark (the run folder's acquire-frames.csv with its target columns) at the first selected frame".into(),
        ));
    }
    let motion_site = if params.motion.enabled { Some(crate::motion::site(rec, reference_frame, l.voxel_mm, &params.motion, &das)?) } else { None };
    let store = Store::at(out);
    store.claim(&identity(rec, params, &region, motion_site.map(|s| s.grid).as_ref(), chunks.len(), truth.is_some()))?;

    let mine = shard.chunks(chunks.len());
    let pending: Vec<usize> = mine.iter().copied().filter(|&c| !store.is_done(c)).collect();
    let total: usize = pending.iter().map(|&c| chunks[c].len()).sum();
    let processed = |computed: usize, frames: usize, timings: Timings| {
        let seconds = started.elapsed().as_secs_f64();
        Processed {
            shard: format!("{}/{}", shard.index, shard.count),
            chunks_total: chunks.len(),
            chunks_of_shard: mine.len(),
            chunks_computed: computed,
            chunks_reused: mine.len() - computed,
            frames_computed: frames,
            seconds,
            frames_per_s: frames as f64 / seconds.max(1e-9),
            timings_ms_per_frame: timings.per_frame_ms(frames),
        }
    };
    if pending.is_empty() {
        return Ok(processed(0, 0, Timings::default()));
    }

    // The PSF from the first frames' isolated bubbles, the same for every
    // chunk and shard (kept, so a resumed run uses the very same one).
    let psf = match store.psf()? {
        Some(p) => p,
        None => {
            let mut plans = ShiftedPlans::new(&rec.sequence, region, das.clone(), 1);
            let mut set = Vec::new();
            for &i in selected.iter().filter(|&&i| rec.check(i)).take(l.psf_frames.max(1)) {
                let mut raw = Vec::new();
                plans.beamform(&rec.frame(i)?, [0; 3], &mut raw)?;
                let mut clean = Vec::new();
                denoise(&raw, &region, &l.denoise, &mut clean);
                set.push((raw, clean));
            }
            let psf = bubbles::psf_of(&set, &region, l)?;
            store.put_psf(&psf)?;
            psf
        }
    };
    let setup = Setup { rec, truth, motion_truth, params, das, region, motion_site, psf, reference_frame, wavelength_mm: rec.sequence.wavelength_mm() };

    let (next, done, stop) = (AtomicUsize::new(0), AtomicUsize::new(0), AtomicBool::new(false));
    let work = || -> Result<Timings, UlmError> {
        let mut worker = Worker::new(&setup)?;
        while !stop.load(Ordering::Relaxed) {
            let Some(&c) = pending.get(next.fetch_add(1, Ordering::Relaxed)) else { break };
            let (chunk, volumes) = worker.chunk(c, c * params.chunk_frames, chunks[c], &|| progress(done.fetch_add(1, Ordering::Relaxed) + 1, total))?;
            timed(&mut worker.timings.store, || store.put(&chunk, &volumes))?;
        }
        Ok(worker.timings)
    };
    let outcomes: Vec<Result<Timings, UlmError>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..params.jobs.min(pending.len()))
            .map(|_| {
                s.spawn(|| {
                    let r = work();
                    if r.is_err() {
                        stop.store(true, Ordering::Relaxed);
                    }
                    r
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("a chunk worker panicked")).collect()
    });
    let mut timings = Timings::default();
    for t in outcomes.into_iter().collect::<Result<Vec<Timings>, _>>()? {
        timings.add(&t);
    }
    Ok(processed(pending.len(), total, timings))
}

impl Setup<'_> {
    /// The landmark's true displacement from the reference frame.
    fn true_motion(&self, frame: u64) -> Option<[f64; 3]> {
        let (t, r) = self.motion_truth?;
        t.frames.get(&frame).map(|f| [0, 1, 2].map(|a| f.target_probe_mm[a] - r[a]))
    }
}

/// A chunk's temporal sums on the region: B-mode (every `bmode_every`-th
/// frame) and contrast power.
struct Sums {
    bmode: Vec<f64>,
    bmode_frames: usize,
    power: Vec<f64>,
}

/// One job's plans and buffers.
struct Worker<'a> {
    setup: &'a Setup<'a>,
    motion: Option<Motion<'a>>,
    contrast: ShiftedPlans<'a>,
    bmode: ShiftedPlans<'a>,
    raw: Vec<f32>,
    clean: Vec<f32>,
    timings: Timings,
}

impl<'a> Worker<'a> {
    fn new(setup: &'a Setup<'a>) -> Result<Worker<'a>, UlmError> {
        // From the truth, nothing is measured: no reference to beamform.
        let measured = setup.motion_site.filter(|_| !setup.params.motion.from_truth);
        let motion = measured.map(|site| Motion::new(setup.rec, &site, setup.reference_frame, &setup.das, setup.params.motion)).transpose()?;
        let contrast = ShiftedPlans::new(&setup.rec.sequence, setup.region, setup.das.clone(), 24);
        let bmode_das = BeamformParams { contrast: Contrast::BMode, beamformer: beamform::Beamformer::Das, ..setup.das.clone() };
        let bmode = ShiftedPlans::new(&setup.rec.sequence, setup.region, bmode_das, 8);
        Ok(Worker { setup, motion, contrast, bmode, raw: Vec::new(), clean: Vec::new(), timings: Timings::default() })
    }

    /// One chunk (`first`: its first frame's place in the selection): its
    /// frames' records and its sums of the B-mode and the contrast power
    /// volumes.
    fn chunk(&mut self, c: usize, first: usize, frames: &[usize], tick: &dyn Fn()) -> Result<(Chunk, Vec<NamedVolume>), UlmError> {
        let s = self.setup;
        let rec = s.rec;
        let mut sums = Sums { bmode: vec![0.0; s.region.len()], bmode_frames: 0, power: vec![0.0; s.region.len()] };
        let (mut records, mut skipped) = (Vec::new(), Vec::new());
        let mut previous = None;
        for (k, &i) in frames.iter().enumerate() {
            let entry = &rec.frames[i];
            if !timed(&mut self.timings.read, || rec.check(i)) {
                skipped.push(entry.frame);
                tick();
                continue;
            }
            let rf = timed(&mut self.timings.read, || rec.frame(i))?;
            let motion = match &mut self.motion {
                _ if s.params.motion.from_truth => {
                    let d = s.true_motion(entry.frame).ok_or_else(|| UlmError::Input(format!("--motion-from-truth: frame {} has no truth", entry.frame)))?;
                    FrameMotion { displacement_mm: d, ..FrameMotion::NONE }
                }
                Some(m) => {
                    let m = timed(&mut self.timings.motion, || m.estimate(&rf, previous))?;
                    // A frame not trusted starts the next one cold.
                    previous = m.trusted.then_some(m.displacement_mm);
                    m
                }
                None => FrameMotion::NONE,
            };
            // Lost (the landmark out of view): no volume can be placed, and
            // the frame's bubbles count as missed.
            // The frame's true bubbles, read once for the labels and the scores.
            let frame_truth = s.truth.map(|t| t.frame(entry.frame)).transpose()?;
            let (found, grid) = if motion.trusted {
                let with_bmode = (first + k).is_multiple_of(s.params.bmode_every);
                self.localise(&rf, frame_truth.as_deref(), motion.displacement_mm, with_bmode, &mut sums)?
            } else {
                (Vec::new(), s.region)
            };
            // Near the zone as the scores need (see truth_reach_mm), and
            // by the part of a voxel the motion's remainder moves it in
            // the reference frame.
            let zone = bubbles::zone_of(&grid, s.psf.half);
            let crowding = bubbles::crowding_mm(&s.psf, &grid);
            let scored = std::time::Instant::now();
            let truth = frame_truth.as_deref().map(|t| bubbles::truth_near(t, &zone, truth_reach_mm(s.wavelength_mm, crowding) + grid.spacing_mm[0]));
            let score = truth.as_ref().map(|t| {
                score(
                    &found.iter().map(|f| f.probe_mm).collect::<Vec<_>>(),
                    &t.iter().map(|b| b.probe_mm).collect::<Vec<_>>(),
                    s.wavelength_mm,
                    &zone,
                    crowding,
                )
            });
            self.timings.score += scored.elapsed().as_secs_f64();
            records.push(FrameRecord {
                frame: entry.frame,
                t_s: crate::acquisition_time_s(s.rec, entry),
                motion,
                true_motion_mm: s.true_motion(entry.frame),
                found,
                truth,
                score,
            });
            tick();
        }
        let volume = |g: &Grid, sum: Vec<f64>| formats::Volume {
            data: sum.into_iter().map(|v| v as f32).collect(),
            dims: g.dims_usize(),
            spacing_mm: g.spacing_mm,
            origin_mm: g.origin_mm.0,
        };
        Ok((
            Chunk { chunk: c, frames: records, skipped_bad_checksum: skipped, bmode_frames: sums.bmode_frames },
            vec![("bmode", volume(&s.region, sums.bmode)), ("power", volume(&s.region, sums.power))],
        ))
    }

    /// One frame on the region moved by `d_mm` (to the nearest voxel): its
    /// B-mode added to the mean's sum when `with_bmode`, its contrast power
    /// to the power Doppler's, its bubbles localised, the rest of the
    /// motion taken off them and each labelled with its true bubble (from
    /// `truth`, the frame's); also the grid the frame was formed on.
    fn localise(
        &mut self,
        rf: &[i16],
        truth: Option<&[TrueBubble]>,
        d_mm: [f64; 3],
        with_bmode: bool,
        sums: &mut Sums,
    ) -> Result<(Vec<Localisation>, Grid), UlmError> {
        let (s, l) = (self.setup, &self.setup.params.localise);
        let shift = self.contrast.nearest_shift(d_mm);
        // The moved grid is the reference grid to within half a voxel:
        // summed where the voxels' reference positions lie.
        let t = &mut self.timings;
        if with_bmode {
            timed(&mut t.bmode, || -> Result<(), UlmError> {
                self.bmode.beamform(rf, shift, &mut self.raw)?;
                for (a, &b) in sums.bmode.iter_mut().zip(&self.raw) {
                    *a += b as f64;
                }
                sums.bmode_frames += 1;
                Ok(())
            })?;
        }
        let grid = timed(&mut t.contrast, || self.contrast.beamform(rf, shift, &mut self.raw))?;
        timed(&mut t.denoise, || denoise(&self.raw, &grid, &l.denoise, &mut self.clean));
        let localised = std::time::Instant::now();
        for (a, &v) in sums.power.iter_mut().zip(&self.raw) {
            *a += (v as f64) * (v as f64);
        }
        let half_lambda = 0.5 * s.wavelength_mm;
        let found = localise(&self.raw, &self.clean, &grid, &s.psf, l.localiser, l.min_ncc)
            .iter()
            .map(|f| Localisation {
                probe_mm: f.probe_mm,
                reference_mm: [0, 1, 2].map(|a| f.probe_mm[a] - d_mm[a]),
                ncc: f.ncc,
                amplitude: f.amplitude,
                truth_id: truth.and_then(|bs| {
                    bs.iter()
                        .map(|b| (b.id, distance(&b.probe_mm, &f.probe_mm)))
                        .filter(|(_, r)| *r <= half_lambda)
                        .min_by(|a, b| a.1.total_cmp(&b.1))
                        .map(|(id, _)| id)
                }),
            })
            .collect();
        self.timings.localise += localised.elapsed().as_secs_f64();
        Ok((found, grid))
    }
}

/// How the chunks become maps.
#[derive(Debug, Clone)]
pub struct FinishParams {
    pub tracks: TrackParams,
    /// Voxel of the maps, mm (the paper: 0.02).
    pub map_voxel_mm: f64,
    /// Frames to keep (gating); None: every frame.
    pub gate: Option<HashSet<u64>>,
    /// Only the frames acquired in the first this many seconds: the maps
    /// a shorter recording would give, from the same chunks. None: all.
    pub until_s: Option<f64>,
}

impl Default for FinishParams {
    fn default() -> Self {
        FinishParams { tracks: TrackParams::default(), map_voxel_mm: 0.02, gate: None, until_s: None }
    }
}

/// The finished reconstruction's figures (what `report.json` holds beside
/// the curve and the files).
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub chunks: usize,
    pub frames_evaluated: usize,
    pub frames_skipped_bad_checksum: Vec<u64>,
    /// Left out by the gate.
    pub frames_gated_out: usize,
    /// Whose bubbles are in the maps: evaluated, not gated out, motion trusted.
    pub frames_in_maps: usize,
    /// The maps stop at the frames acquired in the first this many seconds
    /// (`--until-s`); the mean B-mode and power Doppler are summed by
    /// chunk, so theirs run to the end of the chunk where it falls.
    pub until_s: Option<f64>,
    /// Motion not trusted (confidence below the threshold, or the landmark
    /// out of view): their bubbles are not in the maps.
    pub frames_untrusted_motion: Vec<u64>,
    pub localisations: usize,
    pub psf_samples: usize,
    pub psf_fwhm_um: [f64; 3],
    pub localiser: String,
    pub beamformer: String,
    pub wavelength_mm: f64,
    pub motion_correction: bool,
    /// The maps placed by the simulator's true motion (`--motion-from-truth`,
    /// a diagnosis), not by the measured one.
    pub motion_from_truth: bool,
    pub motion_grid: Option<Grid>,
    /// Largest displacement from the first frame, per axis, mm.
    pub motion_max_abs_mm: [f64; 3],
    pub motion_confidence_median: f64,
    /// Against the landmark's true displacement, over the frames in the
    /// maps after the reference (trusted, and kept by a gate; None without
    /// truth).
    pub motion_error_rms_um: Option<[f64; 3]>,
    /// Each frame's localisations against its true bubbles, probe frame
    /// (left out without truth).
    #[serde(flatten)]
    pub scores: Option<Figures>,
    /// The crowding ellipsoid's semi-axes (see [`crate::score`]).
    pub crowding_mm: [f64; 3],
    /// `scores` for the crowded true bubbles and for the others (None for
    /// a class with nothing in it).
    pub crowded: Option<Figures>,
    pub isolated: Option<Figures>,
    /// What the maps are made of: the kept tracks' smoothed points (and
    /// the frames they filled) against the true bubbles moved back to the
    /// reference frame by their true motion, so the motion correction's
    /// error counts; over the frames the maps use.
    pub tracked: Option<Figures>,
    pub tracked_crowded: Option<Figures>,
    pub tracked_isolated: Option<Figures>,
    pub tracked_frames_scored: usize,
    pub truth_note: Option<String>,
    pub tracks_kept: u64,
    pub tracks_dropped_short: usize,
    /// Share of kept tracks whose every point pairs (within lambda/2) with
    /// one and the same true bubble.
    pub tracks_following_one_bubble: Option<f64>,
    /// Share of the kept tracks' points that pair with their track's most
    /// frequent true bubble: how much of a track follows one, where a
    /// single stray point takes a track out of the share above.
    pub track_points_on_main_bubble: Option<f64>,
    pub map_dims: [u32; 3],
    pub map_voxel_mm: f64,
    pub map_origin_mm: [f64; 3],
    pub fsc_resolution_um: Option<f64>,
    /// The resolution in words: the first crossing (and the last, where
    /// the curve swings), or "finer than the map's Nyquist" when it never
    /// crosses (`fsc_resolution_um` is then null).
    pub fsc_resolution: String,
    /// Where the curve leaves the threshold for good, um.
    pub fsc_last_crossing_um: Option<f64>,
    pub fsc_nyquist_um: f64,
    pub fsc: Fsc,
    /// The true bubbles' own tracks on the same frames, drawn alike
    /// ([`crate::true_tracks`]): how many, and the FSC of their halves,
    /// what perfect localisation and tracking would give on this recording
    /// (None without truth).
    pub true_tracks: Option<u64>,
    pub fsc_true_tracks_resolution_um: Option<f64>,
    pub fsc_true_tracks_resolution: Option<String>,
    pub fsc_true_tracks: Option<Fsc>,
    pub files: Vec<String>,
}

/// The frames the maps use, waiting for the tracks that may still place
/// bubbles in them, then scored (see [`Report::tracked`]); keyed by the
/// tracker's push. A frame is scored once no open track began before it.
#[derive(Default)]
struct TrackedFrames {
    pending: BTreeMap<u64, PendingFrame>,
    total: Scores,
    frames_scored: usize,
}

struct PendingFrame {
    frame: u64,
    t_s: f64,
    /// Reference frame, near the region's zone (None: no truth).
    truth_mm: Option<Vec<[f64; 3]>>,
    placed_mm: Vec<[f64; 3]>,
}

impl TrackedFrames {
    fn frame(&mut self, push: u64, frame: u64, t_s: f64, truth_mm: Option<Vec<[f64; 3]>>) {
        self.pending.insert(push, PendingFrame { frame, t_s, truth_mm, placed_mm: Vec::new() });
    }

    /// A used frame's number and time (None: not used, or scored already).
    fn time_of(&self, push: u64) -> Option<(u64, f64)> {
        self.pending.get(&push).map(|p| (p.frame, p.t_s))
    }

    fn add(&mut self, track: &Track) {
        for p in &track.points {
            if let Some(f) = self.pending.get_mut(&p.push) {
                f.placed_mm.push(p.mm);
            }
        }
    }

    /// Scores (in `zone`) and forgets the frames pushed before `push`.
    fn settle(&mut self, push: u64, lambda_mm: f64, zone: &Zone, crowding_mm: [f64; 3]) {
        let later = self.pending.split_off(&push);
        for f in std::mem::replace(&mut self.pending, later).into_values() {
            if let Some(t) = &f.truth_mm {
                self.total.add(&score(&f.placed_mm, t, lambda_mm, zone, crowding_mm));
                self.frames_scored += 1;
            }
        }
    }
}

/// Where chunk `c` is complete among `stores`.
fn holder(stores: &[Store], c: usize) -> Option<&Store> {
    stores.iter().find(|s| s.is_done(c))
}

/// Reads the chunks of `folders` (one run's output, or the shards' outputs)
/// and writes the maps, the averages, the projections and `report.json`
/// into `out`.
pub fn finish(folders: &[PathBuf], params: &FinishParams, out: &Path) -> Result<Report, UlmError> {
    let stores: Vec<Store> = folders.iter().map(|f| Store::at(f)).collect();
    let id = stores.first().ok_or_else(|| UlmError::Input("no output folders to merge".into()))?.identity()?;
    for s in &stores[1..] {
        let other = s.identity()?;
        if other != id {
            return Err(UlmError::Input(format!(
                "{} and {} were made from different recordings or parameters: their chunks cannot be merged",
                stores[0].dir.display(),
                s.dir.display()
            )));
        }
    }
    if id.params["chunk_format"].as_u64() != Some(CHUNK_FORMAT) {
        return Err(UlmError::Input(format!(
            "{}: chunks of format {} (params.chunk_format); this ulm reads format {CHUNK_FORMAT}: run `ulm reconstruct` again into a new --out",
            stores[0].dir.display(),
            id.params["chunk_format"]
        )));
    }
    let missing: Vec<usize> = (0..id.chunks).filter(|&c| holder(&stores, c).is_none()).collect();
    if !missing.is_empty() {
        return Err(UlmError::Input(format!(
            "{} of {} chunks are missing ({}): run the shards that hold them (or `ulm reconstruct` again with the same --out, which resumes)",
            missing.len(),
            id.chunks,
            list(&missing)
        )));
    }
    let psf: Psf = stores.iter().find_map(|s| s.psf().ok().flatten()).ok_or_else(|| UlmError::Input("no psf.json among the chunks".into()))?;
    let params_json = &id.params;
    let fail = |p: &Path, e: String| UlmError::Write { path: p.display().to_string(), why: e };
    std::fs::create_dir_all(out).map_err(|e| fail(out, e.to_string()))?;
    let csv = |name: &str, header: &str| -> Result<(PathBuf, std::io::BufWriter<std::fs::File>), UlmError> {
        let path = out.join(name);
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path).map_err(|e| fail(&path, e.to_string()))?);
        writeln!(f, "{header}").map_err(|e| fail(&path, e.to_string()))?;
        Ok((path, f))
    };
    let (loc_path, mut loc_csv) = csv("localisations.csv", "frame,x_mm,y_mm,z_mm,x_ref_mm,y_ref_mm,z_ref_mm,ncc,amplitude,truth_bubble")?;
    let (score_path, mut score_csv) = csv("scores.csv", crate::score::CSV_COLUMNS)?;
    let (tracks_path, mut tracks_csv) = csv("tracks.csv", "track,frame,t_s,x_ref_mm,y_ref_mm,z_ref_mm,filled")?;
    let (motion_path, mut motion_csv) = csv(
        "motion.csv",
        "frame,t_s,dx_mm,dy_mm,dz_mm,confidence,landmark_peak_fraction,trusted,iterations,converged,cold_start,truth_dx_mm,truth_dy_mm,truth_dz_mm",
    )?;

    let region = id.region;
    let mut maps = Maps::new(&region, params.map_voxel_mm)?;
    let mut tracker = Tracker::new(params.tracks);
    let mut tracked = TrackedFrames::default();
    let zone = bubbles::zone_of(&region, psf.half);
    let mut true_tracks = if id.has_truth { Some(TrueTracks::new(&region, params.map_voxel_mm, zone, params.tracks.min_points)?) } else { None };
    let crowding = bubbles::crowding_mm(&psf, &region);
    let (mut pure, mut judged) = (0u64, 0u64);
    let (mut on_main, mut points) = (0u64, 0u64);
    // Each kept track: judged as localised, drawn and scored smoothed.
    let mut judge = |t: &Track, maps: &mut Maps, tracked: &mut TrackedFrames| -> Result<(), UlmError> {
        judged += 1;
        if t.points[0].label.is_some() && t.points.iter().all(|p| p.label == t.points[0].label) {
            pure += 1;
        }
        let mut counts = BTreeMap::new();
        for id in t.points.iter().filter_map(|p| p.label) {
            *counts.entry(id).or_insert(0u64) += 1;
        }
        on_main += counts.values().max().copied().unwrap_or(0);
        points += t.points.len() as u64;
        let smooth = t.smoothed(params.tracks.smooth_points, |push| tracked.time_of(push));
        let mut raw = t.points.iter().map(|p| p.push).peekable();
        for p in &smooth.points {
            let filled = raw.next_if_eq(&p.push).is_none();
            writeln!(tracks_csv, "{},{},{:.6},{:.5},{:.5},{:.5},{filled}", t.id, p.frame, p.t_s, p.mm[0], p.mm[1], p.mm[2])
                .map_err(|e| fail(&tracks_path, e.to_string()))?;
        }
        maps.add(&smooth);
        tracked.add(&smooth);
        Ok(())
    };
    let (mut bmode_sum, mut power_sum, mut bmode_frames) = (vec![0f64; region.len()], vec![0f64; region.len()], 0usize);
    let mut total = Scores::default();
    let (mut frames, mut localisations, mut gated_out) = (0usize, 0usize, 0usize);
    // A recording of T s holds the frames before T (T x rate of them).
    let before_until = |t_s: f64| params.until_s.is_none_or(|until| t_s < until);
    let (mut skipped, mut untrusted, mut confidences) = (Vec::new(), Vec::new(), Vec::new());
    let mut max_abs = [0f64; 3];
    let mut motion_error = Vec::new();
    let w = |path: &Path, r: std::io::Result<()>| r.map_err(|e| fail(path, e.to_string()));
    for c in 0..id.chunks {
        let store = holder(&stores, c).expect("checked above");
        let chunk: Chunk = store.get(c)?.expect("checked above");
        if chunk.frames.first().is_some_and(|f| !before_until(f.t_s)) {
            break;
        }
        for (sum, what) in [(&mut bmode_sum, "bmode"), (&mut power_sum, "power")] {
            let v = store.volume(c, what)?;
            if v.data.len() != sum.len() {
                return Err(UlmError::Input(format!("{}: {} voxels, the run's grid has {}", store.volume_path(c, what).display(), v.data.len(), sum.len())));
            }
            for (a, b) in sum.iter_mut().zip(&v.data) {
                *a += *b as f64;
            }
        }
        skipped.extend_from_slice(&chunk.skipped_bad_checksum);
        bmode_frames += chunk.bmode_frames;
        for f in chunk.frames.iter().take_while(|f| before_until(f.t_s)) {
            frames += 1;
            localisations += f.found.len();
            let m = &f.motion;
            confidences.push(m.confidence);
            for a in 0..3 {
                max_abs[a] = max_abs[a].max(m.displacement_mm[a].abs());
            }
            let d = m.displacement_mm;
            let t = f.true_motion_mm.unwrap_or([f64::NAN; 3]);
            w(
                &motion_path,
                writeln!(
                    motion_csv,
                    "{},{:.6},{:.6},{:.6},{:.6},{:.4},{},{},{},{},{},{:.6},{:.6},{:.6}",
                    f.frame,
                    f.t_s,
                    d[0],
                    d[1],
                    d[2],
                    m.confidence,
                    m.landmark_peak_fraction.map_or(String::new(), |r| format!("{r:.4}")),
                    m.trusted,
                    m.iterations,
                    m.converged,
                    m.cold_start,
                    t[0],
                    t[1],
                    t[2]
                ),
            )?;
            for l in &f.found {
                let (p, r) = (l.probe_mm, l.reference_mm);
                w(
                    &loc_path,
                    writeln!(
                        loc_csv,
                        "{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.4},{:.5e},{}",
                        f.frame,
                        p[0],
                        p[1],
                        p[2],
                        r[0],
                        r[1],
                        r[2],
                        l.ncc,
                        l.amplitude,
                        l.truth_id.map_or(String::new(), |i| i.to_string())
                    ),
                )?;
            }
            w(&score_path, writeln!(score_csv, "{},{},{}", f.frame, f.found.len(), Scores::csv(f.score.as_ref())))?;
            if let Some(s) = &f.score {
                total.add(s);
            }
            // A frame left out still counts as a gap for the tracks.
            let in_maps = if params.gate.as_ref().is_some_and(|g| !g.contains(&f.frame)) {
                gated_out += 1;
                false
            } else if !m.trusted {
                untrusted.push(f.frame);
                false
            } else {
                true
            };
            // Over the frames whose bubbles are in the maps (after a gate,
            // the gated frames'); the first frame is the reference: no
            // error by construction.
            if let Some(t) = f.true_motion_mm
                && in_maps
                && frames > 1
            {
                motion_error.push([0, 1, 2].map(|a| d[a] - t[a]));
            }
            let used = if in_maps { &f.found[..] } else { &[][..] };
            if in_maps {
                // The truth where the maps are: moved back by the true
                // motion when the motion is corrected.
                let back = if id.motion.is_some() { f.true_motion_mm } else { Some([0.0; 3]) };
                let truth_ref: Option<Vec<TrueBubble>> = f
                    .truth
                    .as_ref()
                    .zip(back)
                    .map(|(t, d)| t.iter().map(|b| TrueBubble { id: b.id, probe_mm: [0, 1, 2].map(|a| b.probe_mm[a] - d[a]) }).collect());
                if let (Some(t), Some(bubbles)) = (true_tracks.as_mut(), &truth_ref) {
                    t.frame(tracker.pushes(), f.frame, f.t_s, bubbles.iter().map(|b| (b.id, b.probe_mm)));
                }
                tracked.frame(tracker.pushes(), f.frame, f.t_s, truth_ref.map(|t| t.iter().map(|b| b.probe_mm).collect()));
            }
            let pts: Vec<[f64; 3]> = used.iter().map(|l| l.reference_mm).collect();
            let labels: Vec<Option<u64>> = used.iter().map(|l| l.truth_id).collect();
            tracker.push(f.frame, f.t_s, &pts, &labels);
            for t in tracker.take_closed() {
                judge(&t, &mut maps, &mut tracked)?;
            }
            tracked.settle(tracker.oldest_open_push().unwrap_or(tracker.pushes()), id.wavelength_mm, &zone, crowding);
        }
    }
    for (path, f) in [(&loc_path, &mut loc_csv), (&score_path, &mut score_csv), (&motion_path, &mut motion_csv)] {
        w(path, f.flush())?;
    }
    let (rest, dropped) = tracker.finish();
    for t in &rest {
        judge(t, &mut maps, &mut tracked)?;
    }
    w(&tracks_path, tracks_csv.flush())?;
    tracked.settle(u64::MAX, id.wavelength_mm, &zone, crowding);
    let fsc = fsc(&maps.halves[0], &maps.halves[1], maps.grid.dims_usize(), params.map_voxel_mm);
    let true_maps = true_tracks.map(TrueTracks::finish);
    let fsc_true = true_maps.as_ref().map(|m| crate::fsc::fsc(&m.halves[0], &m.halves[1], m.grid.dims_usize(), params.map_voxel_mm));
    let n = frames.max(1) as f64;
    let mean_bmode: Vec<f32> = bmode_sum.iter().map(|v| (v / bmode_frames.max(1) as f64) as f32).collect();
    let power_doppler: Vec<f32> = power_sum.iter().map(|v| (v / n) as f32).collect();
    let files = crate::images::write_maps(out, &maps, &mean_bmode, &region, &power_doppler)?;
    let mut files = files;
    files.extend(["localisations.csv", "scores.csv", "motion.csv", "tracks.csv"].map(String::from));
    files.push(crate::images::write_fsc(out, &fsc, fsc_true.as_ref())?);
    confidences.sort_by(f64::total_cmp);
    let scored = id.has_truth;
    let ((all, crowded, isolated), (tracked_all, tracked_crowded, tracked_isolated)) = (total.figures(), tracked.total.figures());
    Ok(Report {
        chunks: id.chunks,
        frames_evaluated: frames,
        frames_skipped_bad_checksum: skipped,
        frames_gated_out: gated_out,
        frames_in_maps: frames - gated_out - untrusted.len(),
        until_s: params.until_s,
        frames_untrusted_motion: untrusted,
        localisations,
        psf_samples: psf.samples,
        psf_fwhm_um: psf.fwhm_voxels.map(|v| v * region.spacing_mm[0] * 1e3),
        localiser: params_json["localiser"].as_str().unwrap_or("").into(),
        beamformer: params_json["beamformer"].as_str().unwrap_or("").into(),
        wavelength_mm: id.wavelength_mm,
        motion_correction: id.motion.is_some(),
        motion_from_truth: params_json["motion"]["from_truth"].as_bool().unwrap_or(false),
        motion_grid: id.motion,
        motion_max_abs_mm: max_abs,
        motion_error_rms_um: (!motion_error.is_empty())
            .then(|| [0, 1, 2].map(|a| 1e3 * (motion_error.iter().map(|e| e[a] * e[a]).sum::<f64>() / motion_error.len() as f64).sqrt())),
        motion_confidence_median: confidences.get(confidences.len() / 2).copied().unwrap_or(f64::NAN),
        scores: scored.then_some(all),
        crowding_mm: crowding,
        crowded: crowded.filter(|_| scored),
        isolated: isolated.filter(|_| scored),
        tracked: (scored && tracked.frames_scored > 0).then_some(tracked_all),
        tracked_crowded: tracked_crowded.filter(|_| scored),
        tracked_isolated: tracked_isolated.filter(|_| scored),
        tracked_frames_scored: tracked.frames_scored,
        truth_note: (!scored)
            .then(|| format!("no simulator truth ({} not in the run folder, as for a real recording): the scores are left out", crate::truth::BUBBLES_CSV)),
        tracks_kept: maps.tracks,
        tracks_dropped_short: dropped,
        tracks_following_one_bubble: (scored && judged > 0).then(|| pure as f64 / judged as f64),
        track_points_on_main_bubble: (scored && points > 0).then(|| on_main as f64 / points as f64),
        map_dims: maps.grid.dims,
        map_voxel_mm: params.map_voxel_mm,
        map_origin_mm: maps.grid.origin_mm.0,
        fsc_resolution_um: fsc.resolution_um,
        fsc_resolution: fsc.resolution_text(),
        fsc_last_crossing_um: fsc.last_crossing_um,
        fsc_nyquist_um: fsc.nyquist_um,
        fsc,
        true_tracks: true_maps.map(|m| m.tracks),
        fsc_true_tracks_resolution_um: fsc_true.as_ref().and_then(|f| f.resolution_um),
        fsc_true_tracks_resolution: fsc_true.as_ref().map(|f| f.resolution_text()),
        fsc_true_tracks: fsc_true,
        files,
    })
}

/// `0-3, 7, 9-12`.
fn list(v: &[usize]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut k = 0;
    while k < v.len() {
        let mut e = k;
        while e + 1 < v.len() && v[e + 1] == v[e] + 1 {
            e += 1;
        }
        out.push(if e > k { format!("{}-{}", v[k], v[e]) } else { v[k].to_string() });
        k = e + 1;
    }
    out.join(", ")
}

/// Writes `report.json`.
pub fn write_report(report: &Report, processed: Option<&Processed>, out: &Path) -> Result<serde_json::Value, UlmError> {
    let mut json = serde_json::to_value(report).expect("serialises");
    if let Some(p) = processed {
        json["processed"] = serde_json::to_value(p).expect("serialises");
    }
    let path = out.join("report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json).expect("serialises"))
        .map_err(|e| UlmError::Write { path: path.display().to_string(), why: e.to_string() })?;
    Ok(json)
}

/// The frames `residual.csv` (from `ulm residual`) marks in view: the gate
/// of a recording made without tracking.
pub fn gate_from_residual(path: &Path) -> Result<HashSet<u64>, UlmError> {
    let bad = |why: String| UlmError::Input(format!("{}: {why}", path.display()));
    let text = std::fs::read_to_string(path).map_err(|e| bad(format!("{e} (make it with `ulm residual <run>`)")))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().ok_or_else(|| bad("empty".into()))?.split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).ok_or_else(|| bad(format!("no column {name:?}: is this a residual.csv of `ulm residual`?")));
    let (frame, in_view) = (col("frame")?, col("in_view")?);
    let mut keep = HashSet::new();
    for (n, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let (Some(fr), Some(v)) = (f.get(frame), f.get(in_view)) else { return Err(bad(format!("line {}: too few fields", n + 2))) };
        if *v == "true" || *v == "1" {
            keep.insert(fr.parse::<u64>().map_err(|_| bad(format!("line {}: frame {fr:?}", n + 2)))?);
        }
    }
    Ok(keep)
}
