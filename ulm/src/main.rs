//! `ulm`: offline analysis of a recording.
//!
//! `ulm residual <run dir>` measures the residual motion of the landmark
//! (see `ulm::residual`) and writes `residual.json`, `.md`, `.csv` and
//! `.png` into `<run dir>/ulm` (or `--out`).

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
            let params = ulm::residual::Params { voxel_mm, half_size_mm, onset_mm, frames, every, threads, envelope_fwhm_mm, ..Default::default() };
            let bar = indicatif::ProgressBar::new(0);
            bar.set_style(indicatif::ProgressStyle::with_template("residual {bar:40} {pos}/{len} frames, {per_sec}, {eta} left").expect("template"));
            let res = ulm::residual::evaluate(&rec, truth.as_ref(), &params, &|done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
            })?;
            bar.finish_and_clear();
            let out = out.unwrap_or_else(|| run.join("ulm"));
            let title = run.file_name().map_or("recording".into(), |n| n.to_string_lossy().into_owned());
            ulm::residual::write(&res, &out, &title)?;
            println!("{}", serde_json::json!({"out": out, "residual": res}));
            Ok(())
        }
    }
}
