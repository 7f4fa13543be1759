//! `ulm`: offline analysis of a recording.
//!
//! `ulm residual <run dir>` measures the residual motion of the landmark
//! (see `ulm::residual`) and writes `residual.json`, `.md`, `.csv` and
//! `.png`; `ulm localise` finds the bubbles of an AM recording and scores
//! them; `ulm reconstruct` runs the whole chain to maps and their
//! resolution (resumable, `--shard I/N` for a cluster, `ulm merge` for the
//! shards' outputs); `ulm compare` puts reconstructions side by side.
//! Outputs go into `<run dir>/ulm` (or `--out`).

use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "ulm", about = "Offline analysis of a tandem recording")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Residual motion of the landmark in the field of view: weighted
    /// centroid in fine B-mode every frame, displacement from the first,
    /// mean and SD during the motion, against the simulator's truth.
    Residual {
        /// A run folder (rf.bin, rf-index.csv, sequence.json) or an export folder.
        run: PathBuf,
        /// Where the outputs go (default: <run>/ulm).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Frame numbers to evaluate, A..B (default: all).
        #[arg(long, value_parser = acquire::recording::parse_frame_range)]
        frames: Option<std::ops::Range<u64>>,
        /// Evaluate every n-th frame.
        #[arg(long, default_value_t = 1)]
        every: usize,
        /// Voxel of the fine B-mode, mm.
        #[arg(long, default_value_t = 0.1)]
        voxel_mm: f64,
        /// Half the edge of the fine cube that follows the landmark, mm.
        #[arg(long, default_value_t = 1.5)]
        half_size_mm: f64,
        /// Displacement that marks the motion's onset, mm.
        #[arg(long, default_value_t = 0.1)]
        onset_mm: f64,
        /// Beamforming threads (0: every core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// One scatterer's envelope length in depth, mm (0: the full band).
        #[arg(long, default_value_t = 0.2)]
        envelope_fwhm_mm: f64,
    },
    /// Contrast volumes (amplitude modulation through the CoV beamformer),
    /// every bubble localised, scored against the truth: localisations.csv,
    /// scores.csv and localise.json.
    Localise {
        #[command(flatten)]
        args: LocaliseArgs,
    },
    /// The chain to super-resolution maps: motion correction, Lagrangian
    /// contrast volumes, localisation, tracks, density and speed maps,
    /// resolution by Fourier shell correlation, mean B-mode, power Doppler,
    /// projections and report.json. Work is kept in <out>/chunks: run it
    /// again to resume; --shard I/N does one machine's part.
    Reconstruct {
        #[command(flatten)]
        args: LocaliseArgs,
        /// This machine's part: chunks I, I+N, I+2N, ... (I from 0). Each
        /// shard writes its own --out; `ulm merge` makes the maps of all.
        #[arg(long, value_parser = ulm::chunks::Shard::parse)]
        shard: Option<ulm::chunks::Shard>,
        /// Chunks processed at once (each with its share of the cores).
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        /// Selected frames per chunk (the unit resumed and shared out).
        #[arg(long, default_value_t = 64)]
        chunk_frames: usize,
        /// Use the frames as acquired, in the probe frame.
        #[arg(long)]
        no_motion_correction: bool,
        /// Where the motion is measured, X0:X1,Y0:Y1,Z0:Z1 in mm (default:
        /// a 3 mm cube around the landmark of the first frame).
        #[arg(long, value_parser = parse_region, allow_hyphen_values = true)]
        motion_region: Option<[[f64; 2]; 3]>,
        /// Quantile of the reference's voxels the motion's envelope is
        /// clipped at (1: none; for a motion region with bubbles flowing).
        #[arg(long, default_value_t = 1.0)]
        motion_clip_quantile: f64,
        /// Smoothing of both volumes before the motion is measured, FWHM mm.
        #[arg(long, default_value_t = 0.4)]
        motion_smooth_fwhm_mm: f64,
        /// A diagnosis: the simulator's true motion instead of the measured
        /// one (what a perfect motion correction gives the maps).
        #[arg(long)]
        motion_from_truth: bool,
        /// The mean B-mode averages every n-th frame.
        #[arg(long, default_value_t = 8)]
        bmode_every: usize,
        #[command(flatten)]
        maps: MapArgs,
        /// Check the options and stop, before the run folder is read:
        /// what `supervisor sweep` does with its [[maps]] before it records.
        #[arg(long)]
        check: bool,
    },
    /// The maps of several shards' outputs (`ulm reconstruct --shard I/N`),
    /// exactly as one run would make them.
    Merge {
        /// The shards' output folders.
        #[arg(required = true)]
        shards: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        maps: MapArgs,
    },
    /// The FSC the true bubbles' own tracks give, straight from a
    /// pipeline's phantom (no recording, no beamforming): what perfect
    /// localisation and tracking would give over a recording of
    /// --duration-s, to plan its length and concentration. `ulm
    /// reconstruct` reports the same on the frames it used.
    TrueFsc {
        /// A pipeline file, or a run folder (its pipeline.toml: that
        /// recording's phantom and seed).
        pipeline: PathBuf,
        /// The maps' volume, X0:X1,Y0:Y1,Z0:Z1 in mm.
        #[arg(long, value_parser = parse_region, allow_hyphen_values = true)]
        region: [[f64; 2]; 3],
        /// Length of the recording, s (default: the pipeline's run.duration_s).
        #[arg(long)]
        duration_s: Option<f64>,
        /// Every n-th frame of the volume rate, as `ulm reconstruct --every`.
        #[arg(long, default_value_t = 1)]
        every: usize,
        /// Microbubbles per mL (default: the pipeline's).
        #[arg(long)]
        bubbles_per_ml: Option<f64>,
        /// The phantom's seed (default: the pipeline's run.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Voxel of the maps, mm.
        #[arg(long, default_value_t = 0.02)]
        map_voxel_mm: f64,
    },
    /// Several reconstructions side by side: density and B-mode
    /// projections on one scale, and their figures (compare.md, .json).
    Compare {
        /// Reconstruction outputs (folders with report.json, or run folders
        /// reconstructed in place).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(clap::Args)]
struct MapArgs {
    /// Voxel of the maps, mm.
    #[arg(long, default_value_t = 0.02)]
    map_voxel_mm: f64,
    /// Fastest bubble a track follows, mm/s.
    #[arg(long, default_value_t = 20.0)]
    max_speed_mm_s: f64,
    /// Points in each straight-line fit that smooths a track (1: the
    /// tracks as localised).
    #[arg(long, default_value_t = 7, value_parser = clap::value_parser!(u64).range(1..=1000))]
    track_smoothing: u64,
    /// Keep only the frames this residual.csv (from `ulm residual`) marks
    /// in view: the gating of a recording made without tracking.
    #[arg(long)]
    gate: Option<PathBuf>,
    /// Only the frames acquired in the first this many seconds: the maps of
    /// a shorter recording from the same chunks (`ulm merge <out> --until-s
    /// 20 --out <out-20s>`: the resolution against the recording's length).
    #[arg(long)]
    until_s: Option<f64>,
}

impl MapArgs {
    fn params(&self) -> Result<ulm::reconstruct::FinishParams, Box<dyn std::error::Error>> {
        if let Some(t) = self.until_s
            && !(t > 0.0 && t.is_finite())
        {
            return Err(format!("--until-s {t}: give the seconds of recording the maps are made from, a positive number").into());
        }
        Ok(ulm::reconstruct::FinishParams {
            tracks: ulm::tracks::TrackParams { max_speed_mm_s: self.max_speed_mm_s, smooth_points: self.track_smoothing as usize, ..Default::default() },
            map_voxel_mm: self.map_voxel_mm,
            gate: self.gate.as_deref().map(ulm::reconstruct::gate_from_residual).transpose()?,
            until_s: self.until_s,
        })
    }
}

#[derive(clap::Args)]
struct LocaliseArgs {
    /// A run folder recorded with sequence.kind = "am".
    run: PathBuf,
    /// Where the outputs go (default: <run>/ulm).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The volume, X0:X1,Y0:Y1,Z0:Z1 in mm, probe frame (default: the
    /// probe's aperture over the recorded depths, which is slow).
    #[arg(long, value_parser = parse_region, allow_hyphen_values = true)]
    region: Option<[[f64; 2]; 3]>,
    #[arg(long, value_parser = acquire::recording::parse_frame_range)]
    frames: Option<std::ops::Range<u64>>,
    #[arg(long, default_value_t = 1)]
    every: usize,
    /// "ncc-cubic" (the paper's) or "gaussian".
    #[arg(long, default_value = "ncc-cubic", value_parser = ulm::localise::Localiser::from_name)]
    localiser: ulm::localise::Localiser,
    /// What a voxel's value is ("cov": the paper's).
    #[arg(long, default_value = "cov")]
    beamformer: beamform::Beamformer,
    #[arg(long, default_value_t = 0.1)]
    voxel_mm: f64,
    #[arg(long, default_value_t = 0.2)]
    envelope_fwhm_mm: f64,
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Where the contrast volumes are beamformed: "cpu", "gpu" (any
    /// adapter) or "auto" (a hardware GPU where there is one).
    #[arg(long, default_value_t = beamform::Device::Cpu)]
    device: beamform::Device,
}

impl LocaliseArgs {
    fn params(&self) -> ulm::bubbles::LocaliseParams {
        ulm::bubbles::LocaliseParams {
            region_mm: self.region,
            frames: self.frames.clone(),
            every: self.every,
            voxel_mm: self.voxel_mm,
            envelope_fwhm_mm: self.envelope_fwhm_mm,
            threads: self.threads,
            localiser: self.localiser,
            beamformer: self.beamformer,
            device: self.device,
            ..Default::default()
        }
    }
}

/// Writes localisations as they come, to `localisations.csv`.
struct LocalisationsCsv {
    path: PathBuf,
    file: std::io::BufWriter<std::fs::File>,
}

impl LocalisationsCsv {
    fn create(out: &std::path::Path) -> Result<LocalisationsCsv, Box<dyn std::error::Error>> {
        use std::io::Write;
        std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
        let path = out.join("localisations.csv");
        let mut file = std::io::BufWriter::new(std::fs::File::create(&path).map_err(|e| format!("{}: {e}", path.display()))?);
        writeln!(file, "frame,x_mm,y_mm,z_mm,ncc,amplitude")?;
        Ok(LocalisationsCsv { path, file })
    }

    fn write(&mut self, frame: u64, found: &[ulm::localise::Found]) -> Result<(), ulm::UlmError> {
        use std::io::Write;
        for f in found {
            writeln!(self.file, "{frame},{:.5},{:.5},{:.5},{:.4},{:.5e}", f.probe_mm[0], f.probe_mm[1], f.probe_mm[2], f.ncc, f.amplitude)
                .map_err(|e| ulm::UlmError::Write { path: self.path.display().to_string(), why: e.to_string() })?;
        }
        Ok(())
    }
}

/// A progress bar over frames, with the time remaining.
struct Progress(indicatif::ProgressBar);

impl Progress {
    fn new(what: &str) -> Progress {
        let bar = indicatif::ProgressBar::new(0);
        bar.set_style(
            indicatif::ProgressStyle::with_template(&format!("{what} {{bar:40}} {{pos}}/{{len}} frames, {{per_sec}}, {{eta}} left")).expect("template"),
        );
        Progress(bar)
    }

    fn show(&self, done: usize, total: usize) {
        self.0.set_length(total as u64);
        self.0.set_position(done as u64);
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.0.finish_and_clear();
    }
}

/// `X0:X1,Y0:Y1,Z0:Z1` in mm.
fn parse_region(s: &str) -> Result<[[f64; 2]; 3], String> {
    let axes: Vec<&str> = s.split(',').collect();
    let bad = || format!("{s:?}: expected X0:X1,Y0:Y1,Z0:Z1 in mm");
    if axes.len() != 3 {
        return Err(bad());
    }
    let mut r = [[0.0; 2]; 3];
    for (a, t) in axes.iter().enumerate() {
        let (lo, hi) = t.split_once(':').ok_or_else(bad)?;
        r[a] = [lo.trim().parse().map_err(|_| bad())?, hi.trim().parse().map_err(|_| bad())?];
    }
    Ok(r)
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("ulm: {e}");
        std::process::exit(2);
    }
}

fn run(cli: Cli) -> Result<(), Box<dyn std::error::Error>> {
    match cli.command {
        Command::Residual { run, out, frames, every, voxel_mm, half_size_mm, onset_mm, threads, envelope_fwhm_mm } => {
            let rec = acquire::recording::Recording::open(&run)?;
            let truth = ulm::truth::Truth::read(&run)?;
            let params = ulm::residual::ResidualParams { voxel_mm, half_size_mm, onset_mm, frames, every, threads, envelope_fwhm_mm, ..Default::default() };
            let bar = Progress::new("residual");
            let res = ulm::residual::evaluate(&rec, truth.as_ref(), &params, &|done, total| bar.show(done, total))?;
            drop(bar);
            let out = out.unwrap_or_else(|| run.join("ulm"));
            let title = run.file_name().map_or("recording".into(), |n| n.to_string_lossy().into_owned());
            ulm::residual::write(&res, &out, &title)?;
            println!("{}", serde_json::json!({"out": out, "residual": res}));
            Ok(())
        }
        Command::Localise { args } => {
            use std::io::Write;
            let rec = acquire::recording::Recording::open(&args.run)?;
            let truth = ulm::truth::BubbleTruth::read(&args.run, args.frames.as_ref())?;
            let params = args.params();
            let out = args.out.clone().unwrap_or_else(|| args.run.join("ulm"));
            let mut csv = LocalisationsCsv::create(&out)?;
            let bar = Progress::new("localise");
            let (summary, per_frame) =
                ulm::bubbles::run(&rec, truth.as_ref(), &params, &mut |frame, found| csv.write(frame, found), &|done, total| bar.show(done, total))?;
            drop(bar);
            csv.file.flush()?;
            let mut scores = format!("{}\n", ulm::score::CSV_COLUMNS);
            for f in &per_frame {
                scores.push_str(&format!("{},{},{}\n", f.frame, f.found, ulm::score::Scores::csv(f.score.as_ref())));
            }
            std::fs::write(out.join("scores.csv"), scores)?;
            std::fs::write(out.join("localise.json"), serde_json::to_string_pretty(&summary)?)?;
            println!("{}", serde_json::json!({"out": out, "localise": summary}));
            Ok(())
        }
        Command::Reconstruct {
            args,
            shard,
            jobs,
            chunk_frames,
            no_motion_correction,
            motion_region,
            motion_clip_quantile,
            motion_smooth_fwhm_mm,
            motion_from_truth,
            bmode_every,
            maps,
            check,
        } => {
            let finish = maps.params()?;
            let params = ulm::reconstruct::ReconstructParams {
                localise: args.params(),
                motion: ulm::motion::MotionParams {
                    enabled: !no_motion_correction,
                    region_mm: motion_region,
                    clip_quantile: motion_clip_quantile,
                    smooth_fwhm_mm: motion_smooth_fwhm_mm,
                    from_truth: motion_from_truth,
                    ..Default::default()
                },
                chunk_frames,
                jobs,
                bmode_every,
            };
            if check {
                params.check()?;
                println!("{}", serde_json::json!({"check": "ok"}));
                return Ok(());
            }
            let rec = acquire::recording::Recording::open(&args.run)?;
            let truth = ulm::truth::BubbleTruth::read(&args.run, args.frames.as_ref())?;
            let shard = shard.unwrap_or(ulm::chunks::Shard::WHOLE);
            let out = args.out.clone().unwrap_or_else(|| args.run.join("ulm"));
            let bar = Progress::new("reconstruct");
            let motion_truth = ulm::truth::Truth::read(&args.run)?;
            let processed = ulm::reconstruct::process(&rec, truth.as_ref(), motion_truth.as_ref(), &params, &out, shard, &|done, total| bar.show(done, total))?;
            drop(bar);
            if shard.count > 1 {
                println!(
                    "{}",
                    serde_json::json!({"out": out, "processed": processed, "next": "when every shard is done: ulm merge <their --out folders> --out <folder>"})
                );
                return Ok(());
            }
            let report = ulm::reconstruct::finish(std::slice::from_ref(&out), &finish, &out)?;
            let json = ulm::reconstruct::write_report(&report, Some(&processed), &out)?;
            ulm::page::write(&out, &json)?;
            println!("{}", serde_json::json!({"out": out, "report": json}));
            Ok(())
        }
        Command::Merge { shards, out, maps } => {
            let report = ulm::reconstruct::finish(&shards, &maps.params()?, &out)?;
            let json = ulm::reconstruct::write_report(&report, None, &out)?;
            ulm::page::write(&out, &json)?;
            println!("{}", serde_json::json!({"out": out, "report": json}));
            Ok(())
        }
        Command::TrueFsc { pipeline, region, duration_s, every, bubbles_per_ml, seed, map_voxel_mm } => {
            let json = true_fsc(&pipeline, region, duration_s, every, bubbles_per_ml, seed, map_voxel_mm)?;
            println!("{json}");
            Ok(())
        }
        Command::Compare { runs, out } => {
            let json = ulm::compare::compare(&runs, &out)?;
            println!("{}", serde_json::json!({"out": out, "compare": json}));
            Ok(())
        }
    }
}

/// `ulm true-fsc`: the phantom of `pipeline` (a file or a run folder), its
/// bubbles' true tracks over the recording's frames, their FSC.
fn true_fsc(
    pipeline: &std::path::Path,
    region_mm: [[f64; 2]; 3],
    duration_s: Option<f64>,
    every: usize,
    bubbles_per_ml: Option<f64>,
    seed: Option<u64>,
    map_voxel_mm: f64,
) -> Result<serde_json::Value, Box<dyn std::error::Error>> {
    let file = if pipeline.is_dir() { pipeline.join(wire::run::PIPELINE_FILE) } else { pipeline.to_path_buf() };
    let text = std::fs::read_to_string(&file).map_err(|e| format!("{}: {e} (give a pipeline file or a run folder)", file.display()))?;
    let mut cfg = wire::config::Pipeline::from_toml(&text).map_err(|e| format!("{}: {e}", file.display()))?;
    if let Some(c) = bubbles_per_ml {
        if !(c > 0.0 && c.is_finite()) {
            return Err(format!("--bubbles-per-ml {c}: must be a positive number").into());
        }
        cfg.phantom.bubbles_per_ml = c;
    }
    cfg.run.seed = seed.unwrap_or(cfg.run.seed);
    let duration_s = duration_s.unwrap_or(cfg.run.duration_s);
    if !(duration_s > 0.0 && duration_s.is_finite()) || every == 0 {
        return Err(format!("--duration-s {duration_s}, --every {every}: both must be positive").into());
    }
    let plan = acquire::Plan::new(&cfg).map_err(|e| format!("{}: {e}", file.display()))?;
    // The region as `ulm reconstruct` grids it, and the same zone inside it.
    let defaults = ulm::bubbles::LocaliseParams::default();
    let region = ulm::bubbles::grid_of(region_mm, defaults.voxel_mm)?;
    let zone = ulm::bubbles::zone_of(&region, defaults.psf_half);
    let tracks = ulm::true_tracks::TrueTracks::new(&region, map_voxel_mm, zone, ulm::tracks::TrackParams::default().min_points)?;
    let rate_hz = cfg.sequence.volume_rate_hz;
    let frames = (duration_s * rate_hz).floor() as u64;
    let maps = ulm::true_tracks::of_phantom(&plan.phantom, (0..frames).step_by(every).map(|f| f as f64 / rate_hz), tracks);
    if maps.tracks < 2 {
        return Err(format!("{} true tracks in the region over {duration_s} s: an FSC needs two halves; give a region over the channels, a longer --duration-s or a higher --bubbles-per-ml", maps.tracks).into());
    }
    let fsc = ulm::fsc::fsc(&maps.halves[0], &maps.halves[1], maps.grid.dims_usize(), map_voxel_mm);
    Ok(serde_json::json!({
        "pipeline": file,
        "duration_s": duration_s,
        "frames": frames.div_ceil(every as u64),
        "bubbles_per_ml": cfg.phantom.bubbles_per_ml,
        "seed": cfg.run.seed,
        "true_tracks": maps.tracks,
        "fsc_resolution_um": fsc.resolution_um,
        "fsc_resolution": fsc.resolution_text(),
        "fsc_last_crossing_um": fsc.last_crossing_um,
        "fsc_nyquist_um": fsc.nyquist_um,
        "fsc": fsc,
    }))
}
