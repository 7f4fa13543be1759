//! `supervisor`: runs a tandem pipeline.
//!
//! `supervisor start pipeline.toml [--set section.key=value]... [--out DIR]`
//! starts every stage, runs the acquisition, stops everything, and writes
//! the run folder. `supervisor sweep sweep.toml [--out DIR [--resume]]` runs a list of
//! runs and writes their results table and plots. `supervisor status|estop|
//! stop <run dir>` talk to a running pipeline through its control socket.
//! Exit codes: 0 the run (or
//! every run) completed; 1 it started but failed or was interrupted (the run
//! folder says how far it got); 2 nothing was started (bad pipeline, sweep,
//! arguments, missing executable).

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use supervisor::pipeline::Override;
use supervisor::run::{Outcome, StartOptions, start};

#[derive(Parser)]
#[command(
    name = "supervisor",
    version,
    about = "Runs a tandem pipeline: simulated scanner, beamformer, registration, robot control and arm controller, each its own process."
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Start a pipeline, run it for run.duration_s, stop it, write the report.
    Start {
        /// The pipeline file (TOML), e.g. pipelines/demo.toml.
        pipeline: PathBuf,
        /// Override any value of the file: --set motion.speed_mm_s=3 (repeatable).
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        set: Vec<String>,
        /// The run folder (default: a new folder under run.out_dir).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Print only the report path and the outcome.
        #[arg(long, short)]
        quiet: bool,
    },
    /// Run a list of runs (a sweep file: pipelines/paper-protocol.toml) and
    /// write their results table (results.md, results.csv) and plots.
    Sweep {
        /// The sweep file (TOML).
        sweep: PathBuf,
        /// The sweep folder (default: a new folder under sweep.out_dir).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Continue the sweep in --out: keep the runs that completed there,
        /// run the rest again.
        #[arg(long, requires = "out")]
        resume: bool,
        /// Check the sweep file (every run's pipeline, every maps entry's
        /// options) and stop: nothing is run or written.
        #[arg(long, conflicts_with = "resume")]
        check: bool,
    },
    /// A running pipeline's stages, pids, restarts, frame counters and
    /// safety state, as JSON.
    Status {
        /// The run folder.
        run_dir: PathBuf,
    },
    /// Emergency stop of the arm of a running pipeline (level 3); the
    /// acquisition goes on.
    Estop { run_dir: PathBuf },
    /// Release the e-stop of a running pipeline's arm and bring it back to
    /// standby (once it is at rest and a person has checked it is safe);
    /// the robot stage tracks again with its next estimate.
    Reset { run_dir: PathBuf },
    /// Stop a running pipeline cleanly (its records and report are written).
    Stop { run_dir: PathBuf },
    /// Replace a stage of a running pipeline (beamform or register): the new
    /// process starts beside the old one, takes over once ready, and the old
    /// one stops. The acquisition drops nothing.
    Swap {
        run_dir: PathBuf,
        /// beamform or register.
        stage: String,
        /// The replacement's executable (default: the stage's own).
        #[arg(long, value_name = "PATH")]
        exec: Option<String>,
        /// The replacement's arguments (default: the stage's own).
        #[arg(last = true)]
        args: Vec<String>,
    },
}

/// Sends one control request and prints the reply; exits.
fn control(run_dir: &std::path::Path, request: supervisor::control::Request) -> ! {
    match supervisor::control::send(run_dir, &request) {
        Ok(reply) => {
            let shown = if request == supervisor::control::Request::Status { &reply["status"] } else { &reply };
            println!("{}", serde_json::to_string_pretty(shown).unwrap_or_default());
            // Refused (an e-stop with no controller, a reset with no e-stop): say so in the exit code too.
            std::process::exit(if reply["ok"] == false { 1 } else { 0 })
        }
        Err(e) => {
            eprintln!("supervisor: {e}");
            std::process::exit(2)
        }
    }
}

fn main() {
    let cli = Cli::parse();
    let (pipeline, set, out, quiet) = match cli.command {
        Cmd::Start { pipeline, set, out, quiet } => (pipeline, set, out, quiet),
        Cmd::Status { run_dir } => control(&run_dir, supervisor::control::Request::Status),
        Cmd::Estop { run_dir } => control(&run_dir, supervisor::control::Request::EStop { source: Some("command line".into()) }),
        Cmd::Reset { run_dir } => control(&run_dir, supervisor::control::Request::Reset),
        Cmd::Stop { run_dir } => control(&run_dir, supervisor::control::Request::Stop { source: Some("command line".into()) }),
        Cmd::Swap { run_dir, stage, exec, args } => swap(&run_dir, stage, exec, args),
        Cmd::Sweep { sweep, out, resume: _, check: true } => match supervisor::sweep::check(&sweep, out.as_deref()) {
            Ok(summary) => {
                println!("{summary}");
                std::process::exit(0);
            }
            Err(e) => {
                eprintln!("supervisor: {e}");
                std::process::exit(2);
            }
        },
        Cmd::Sweep { sweep, out, resume, check: false } => match supervisor::sweep::sweep(&sweep, out.as_deref(), resume, true) {
            Ok(o) => {
                println!("{}", o.folder.join("results.md").display());
                eprintln!("supervisor: {} of {} runs completed", o.runs_completed, o.runs);
                if o.maps > 0 {
                    eprintln!("supervisor: {} of {} maps made", o.maps_made, o.maps);
                }
                std::process::exit(if o.runs_completed == o.runs && o.maps_made == o.maps && o.maps_compared { 0 } else { 1 });
            }
            Err(e) => {
                eprintln!("supervisor: {e}");
                std::process::exit(2);
            }
        },
    };
    let overrides: Result<Vec<Override>, _> = set.iter().map(|s| Override::parse(s)).collect();
    let overrides = match overrides {
        Ok(o) => o,
        Err(e) => {
            eprintln!("supervisor: {e}");
            std::process::exit(2);
        }
    };
    let opts = StartOptions { pipeline, overrides, out, verbose: !quiet };
    let result = match start(&opts) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("supervisor: {e}");
            eprintln!("supervisor: nothing was started");
            std::process::exit(2);
        }
    };
    if let Some(r) = &result.report {
        if !quiet {
            print_summary(r);
        }
        if let Some(why) = r["ended_early"].as_str() {
            eprintln!("supervisor: the run ended early: {why}");
        }
    }
    if let Some(e) = &result.report_error {
        eprintln!("supervisor: no figures: {e}");
    }
    if result.leftover_shm > 0 {
        eprintln!("supervisor: warning: {} shared-memory files of this run could not be removed", result.leftover_shm);
    }
    println!("{}", result.run_dir.join("report.json").display());
    match result.outcome {
        Outcome::Completed => std::process::exit(0),
        Outcome::Stopped => {
            eprintln!("supervisor: run stopped on request; what was recorded is kept");
            std::process::exit(0)
        }
        Outcome::Failed(why) => {
            eprintln!("supervisor: run failed: {why}");
            std::process::exit(1)
        }
        Outcome::Interrupted => {
            eprintln!("supervisor: run interrupted; what was recorded is kept");
            std::process::exit(1)
        }
    }
}

/// Asks for a swap and waits until it is done or failed.
fn swap(run_dir: &std::path::Path, stage: String, exec: Option<String>, args: Vec<String>) -> ! {
    use supervisor::control::{Request, send};
    let args = (!args.is_empty()).then_some(args);
    let started = match send(run_dir, &Request::Swap { stage: stage.clone(), exec, args }) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("supervisor: {e}");
            std::process::exit(2)
        }
    };
    eprintln!("supervisor: {stage}: replacement started, pid {}", started["pid"]);
    let until = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while std::time::Instant::now() < until {
        std::thread::sleep(std::time::Duration::from_millis(50));
        let Ok(status) = send(run_dir, &Request::Status) else { break };
        let last = &status["status"]["last_swap"];
        if last["pid"] == started["pid"] && last["outcome"] != "pending" {
            println!("{}", serde_json::to_string_pretty(last).unwrap_or_default());
            std::process::exit(if last["outcome"] == "done" { 0 } else { 1 });
        }
    }
    eprintln!("supervisor: the swap did not finish (the run ended, or it took over 60 s)");
    std::process::exit(1)
}

fn print_summary(r: &serde_json::Value) {
    let f = |v: &serde_json::Value| v.as_f64().map_or("-".to_string(), |x| format!("{x:.3}"));
    let res = &r["residual_mm"];
    eprintln!(
        "supervisor: {} frames acquired ({} dropped) at {} Hz; {} processed; tracking {}",
        r["frames_acquired"],
        r["frames_dropped"],
        f(&r["volume_rate_hz"]),
        r["frames_processed"],
        r["tracking"]
    );
    eprintln!("supervisor: loop latency p50 {} ms, p99 {} ms", f(&r["loop_latency_ms"]["p50"]), f(&r["loop_latency_ms"]["p99"]));
    eprintln!(
        "supervisor: residual mm (mean +- sd): lateral {} +- {}, elevational {} +- {}, axial {} +- {}, norm max {}",
        f(&res["lateral"]["mean"]),
        f(&res["lateral"]["sd"]),
        f(&res["elevational"]["mean"]),
        f(&res["elevational"]["sd"]),
        f(&res["axial"]["mean"]),
        f(&res["axial"]["sd"]),
        f(&res["norm"]["max"])
    );
    eprintln!("supervisor: landmark in view in {} of frames", f(&r["in_fov_fraction"]));
    let rec = &r["acquire"]["recording"];
    if rec.is_object() {
        let dropped = rec["frames_dropped_slow_disk"].as_u64().unwrap_or(0);
        let behind = if dropped > 0 { format!(", {dropped} dropped from it (the disk was behind)") } else { String::new() };
        match rec["stopped"].as_str() {
            Some(why) => eprintln!("supervisor: recording: {} frames{behind}; stopped at frame {}: {why}", rec["frames"], rec["stopped_at_frame"]),
            None => eprintln!("supervisor: recording: {} frames{behind}", rec["frames"]),
        }
    }
    let lost: Vec<String> =
        r["records_lost"].as_object().into_iter().flatten().filter(|(_, n)| n.as_u64().unwrap_or(0) > 0).map(|(k, n)| format!("{k} {n}")).collect();
    if !lost.is_empty() {
        eprintln!("supervisor: lines of records not written (the stages went on): {}", lost.join(", "));
    }
}
