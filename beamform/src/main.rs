//! `beamform`: the imaging stage. Reads the sequence descriptor, finds the
//! landmark once in a first, larger volume, then beamforms the tracking cube
//! around it from the newest RF frame, every time it can, straight from the
//! RF in shared memory into a loaned volume sample.
//!
//! Its tools run the same beamformer without a pipeline: `beamform volume`
//! (channel data from NumPy to a NIfTI volume) and `beamform bench`.

use beamform::{BeamformError, BeamformParams, BeamformPlan, grids, locate, tracking};
use beamform::{Beamformer, Channels, Contrast, Input, Interpolation, Kernel};
use iceoryx2::prelude::*;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use wire::clock::now_ns;
use wire::config::ReceiveAperture;
use wire::messages::ShortName;
use wire::run::{RunContext, main_with};
use wire::sequence::SequenceDescriptor;
use wire::{Grid, VolumeHeader, VolumeKind, iox, services};

#[derive(clap::Parser)]
#[command(
    name = "beamform",
    about = "The imaging stage, and the beamformer on files",
    after_help = "As a pipeline stage, the supervisor starts it as `beamform --run-dir DIR` (DIR holds pipeline.toml)."
)]
struct Cli {
    #[command(subcommand)]
    tool: Tool,
}

#[derive(clap::Subcommand)]
enum Tool {
    /// Timings on built-in data, as one JSON object.
    ///
    /// The stage's volumes and a fine one, on RF of the default phantom,
    /// every core, the pipeline's beamform settings.
    Bench(BenchArgs),
    /// One frame of channel data (NumPy) to a NIfTI volume, no pipeline.
    ///
    /// Prints the volume's grid, the kernel and the time as JSON.
    Volume(Box<VolumeArgs>),
}

/// `beamform bench`: where it runs.
#[derive(clap::Args)]
struct BenchArgs {
    /// The CPU's engines, the GPU's (any adapter, a software one too), or
    /// a hardware GPU where there is one. On a GPU each case also gives the
    /// upload, kernel and read-back times apart, and how far its volume is
    /// from the CPU's.
    #[arg(long, default_value_t = wire::config::Beamform::default().device)]
    device: beamform::Device,
}

/// `beamform volume`: one of `--rf` and `--iq`, the sequence, the output.
/// Every beamform setting defaults to the pipeline's (`[beamform]`).
#[derive(clap::Args)]
#[command(group = clap::ArgGroup::new("channel_data").required(true).args(["rf", "iq"]))]
struct VolumeArgs {
    /// RF channel data: int16 NumPy, (events, channels, samples), at the
    /// sequence's sampling frequency.
    #[arg(long, value_name = "RF.npy")]
    rf: Option<PathBuf>,
    /// IQ channel data: complex64 NumPy (events, channels, samples), or
    /// float32 with a last axis of 2, at the sequence's sampling frequency
    /// (the IQ rate); needs --demodulation-hz.
    #[arg(long, value_name = "IQ.npy", requires = "demodulation_hz")]
    iq: Option<PathBuf>,
    /// The frequency the IQ was demodulated at, Hz.
    #[arg(long, value_name = "HZ", conflicts_with = "rf", allow_hyphen_values = true)]
    demodulation_hz: Option<f64>,
    /// The sequence descriptor the channel data were acquired with (JSON).
    #[arg(long, value_name = "SEQUENCE.json")]
    sequence: PathBuf,
    /// The volume, probe frame, mm: "view" (the landmark-finding view),
    /// "tracking:X,Y,Z" (the stage's cube centred there) or
    /// "X0:X1,Y0:Y1,Z0:Z1@SPACING" (spacing in [0.01, 5] mm).
    #[arg(long, value_name = "SPEC", default_value = "view", allow_hyphen_values = true)]
    grid: String,
    /// Which inner loop runs.
    #[arg(long, default_value_t = wire::config::Beamform::default().kernel)]
    kernel: Kernel,
    /// Where it runs (a GPU ignores --kernel and --threads).
    #[arg(long, default_value_t = wire::config::Beamform::default().device)]
    device: beamform::Device,
    /// What the volume shows ("am" needs an amplitude-modulation sequence).
    #[arg(long, default_value_t = wire::config::Beamform::default().contrast)]
    contrast: Contrast,
    /// What a voxel's value is.
    #[arg(long, default_value_t = wire::config::Beamform::default().beamformer)]
    beamformer: Beamformer,
    /// How the channel data are read between samples.
    #[arg(long, default_value_t = wire::config::Beamform::default().interpolation)]
    interpolation: Interpolation,
    /// One scatterer's envelope length in depth (FWHM), mm, in [0, 5]; 0:
    /// the full band (Hilbert envelope).
    #[arg(long, value_name = "MM", default_value_t = wire::config::Beamform::default().envelope_fwhm_mm, value_parser = envelope_fwhm_mm, allow_hyphen_values = true)]
    envelope_fwhm_mm: f64,
    /// Beamforming threads (0: every core).
    #[arg(long, value_name = "N", default_value_t = wire::config::Beamform::default().threads)]
    threads: u32,
    /// The elements summed: "all", "sparse:N" (every Nth along each axis;
    /// "tracking:..." grids then space their lateral voxels N pitches
    /// apart), "sub-aperture:K" or "centre:CxR".
    #[arg(long, value_name = "APERTURE", default_value = "all")]
    aperture: String,
    /// The NIfTI volume to write (.nii, or .nii.gz compressed); with
    /// --complex a NumPy file (.npy).
    #[arg(long, value_name = "VOLUME.nii[.gz]")]
    out: PathBuf,
    /// Write the complex delay-and-sum instead of magnitudes: complex64
    /// NumPy of shape (x, y, z), before the CoV weight (the image where
    /// nearby echoes add linearly, to fit several scatterers to). Needs a
    /// column kernel ("avx2" or "portable") where the lattice would apply.
    #[arg(long)]
    complex: bool,
}

/// `--envelope-fwhm-mm`: the range the pipeline file allows.
fn envelope_fwhm_mm(text: &str) -> Result<f64, String> {
    match text.trim().parse::<f64>() {
        Ok(mm) if (0.0..=5.0).contains(&mm) => Ok(mm),
        _ => Err("a length in mm in [0, 5] (0: the full band)".into()),
    }
}

fn main() {
    wire::run::tools(|cli: Cli| match cli.tool {
        Tool::Bench(args) => bench(args),
        Tool::Volume(args) => volume_from_files(*args),
    });
    main_with("beamform", run)
}

/// The stage's own volumes and a fine one, on RF of the default phantom
/// (the paper's probe size, one plane wave), every core, as the stage
/// runs them (the pipeline's default beamform settings).
fn bench(args: BenchArgs) -> Result<(), Box<dyn std::error::Error>> {
    let cfg = wire::config::Pipeline::default();
    let mut scanner = acquire::Scanner::plan(&cfg)?;
    let mut rf = vec![0i16; scanner.frame_len()];
    scanner.acquire(0, 0.0, &wire::Pose::at(wire::WorldMm::ZERO), wire::WorldMm::ZERO, &mut rf)?;
    let seq = scanner.sequence.clone();
    let b = &cfg.beamform;
    let params = BeamformParams { idle_workers: false, aperture: ReceiveAperture::All, device: args.device, ..BeamformParams::from_config(b)? };
    let centre = wire::ProbeMm([0.0, 0.0, 25.0]);
    let cube = grids::tracking_cube(&seq, 0, b, ReceiveAperture::All, centre);
    let budget = BeamformParams { aperture: ReceiveAperture::BUDGET, aperture_centre_mm: [0.0; 2], ..params.clone() };
    let fine = Grid::spanning(wire::ProbeMm([-2.5, -2.5, 22.5]), wire::ProbeMm([2.5, 2.5, 27.5]), 0.1);
    let cov = BeamformParams { beamformer: Beamformer::Cov, ..params.clone() };
    let sinc = BeamformParams { interpolation: Interpolation::Sinc, ..params.clone() };
    // IQ at 2 fc, as a scanner would deliver it (demodulated once here).
    let fc = seq.probe.centre_frequency_hz;
    let (iq_seq, iq) = beamform::analytic::demodulate(&seq, &rf, fc, 2);
    let iq_params = BeamformParams { input: Input::Iq { demodulation_hz: fc }, ..params.clone() };
    // The contrast volumes offline ULM forms (the default sequence is AM).
    let am = BeamformParams { contrast: Contrast::AmplitudeModulation, ..params.clone() };
    let am_cov = BeamformParams { beamformer: Beamformer::Cov, ..am.clone() };
    let cases = [
        ("coarse_tracking_cube", cube, &params, 41, false),
        ("tracking_cube_budget", grids::tracking_cube(&seq, 0, b, ReceiveAperture::BUDGET, centre), &budget, 41, false),
        ("full_view", grids::locate_view(&seq, 0, b, cfg.sequence.depth_mm), &params, 5, false),
        ("fine_0.1mm", fine, &params, 5, false),
        ("coarse_tracking_cube_cov", cube, &cov, 21, false),
        ("fine_0.1mm_cov", fine, &cov, 5, false),
        ("fine_0.1mm_sinc", fine, &sinc, 5, false),
        ("coarse_tracking_cube_iq", cube, &iq_params, 21, true),
        ("coarse_tracking_cube_am", cube, &am, 21, false),
        ("fine_0.1mm_am_cov", fine, &am_cov, 5, false),
    ];
    let interval_ms = 1e3 / cfg.sequence.volume_rate_hz;
    // What "auto" takes on this machine with these threads, from the
    // whole aperture's cube.
    let mut auto_aperture = None;
    let mut out = serde_json::Map::new();
    for (name, grid, params, runs, from_iq) in cases {
        let case_seq = if from_iq { &iq_seq } else { &seq };
        let plan = BeamformPlan::new(case_seq, grid, params)?;
        let mut scratch = plan.scratch();
        let mut vol = vec![0f32; grid.len()];
        let beamform = |plan: &BeamformPlan, scratch: &mut beamform::Scratch, vol: &mut [f32]| {
            if from_iq { plan.beamform_iq(&iq, scratch, vol) } else { plan.beamform(&rf, scratch, vol) }
        };
        #[cfg(feature = "gpu")]
        let mut steps = Vec::new();
        let ms = wire::stats::median_ms(runs, || {
            let done = beamform(&plan, &mut scratch, &mut vol);
            #[cfg(feature = "gpu")]
            if let Some(g) = plan.gpu() {
                steps.push(g.timings());
            }
            done
        })?;
        if name == "coarse_tracking_cube" {
            auto_aperture = Some(tracking::keeps_whole_aperture(ms, &plan, rayon::current_num_threads(), interval_ms));
        }
        let elements = beamform::aperture::elements(&seq, params.aperture, params.aperture_centre_mm)?.len();
        #[cfg_attr(not(feature = "gpu"), allow(unused_mut))]
        let mut case = serde_json::json!({
                "dims": grid.dims, "spacing_mm": grid.spacing_mm, "voxels": grid.len(), "kernel": plan.engine().name(),
                "beamformer": params.beamformer, "interpolation": params.interpolation,
                "input": if from_iq { "iq at 2 fc" } else { "rf at 4 fc" },
                "aperture": params.aperture.to_string(), "elements": elements,
                "median_ms": ms, "voxel_channels_per_s": grid.len() as f64 * elements as f64 / (ms * 1e-3), "runs": runs,
                "adapter": plan.adapter(),
        });
        // On a GPU: where the time goes, and the volume against the CPU's.
        #[cfg(feature = "gpu")]
        if plan.gpu().is_some() {
            let median = |f: fn(&beamform::gpu::GpuTimings) -> f64| wire::stats::median(&mut steps.iter().map(f).collect::<Vec<_>>());
            case["upload_ms"] = serde_json::json!(median(|t| t.upload_ms));
            case["kernel_ms"] = serde_json::json!(median(|t| t.kernel_ms));
            case["readback_ms"] = serde_json::json!(median(|t| t.readback_ms));
            let cpu = BeamformPlan::new(case_seq, grid, &BeamformParams { device: beamform::Device::Cpu, ..params.clone() })?;
            let mut cpu_vol = vec![0f32; grid.len()];
            beamform(&cpu, &mut cpu.scratch(), &mut cpu_vol)?;
            let peak = cpu_vol.iter().cloned().fold(0f32, f32::max);
            let worst = cpu_vol.iter().zip(&vol).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            case["cpu_kernel"] = serde_json::json!(cpu.engine().name());
            case["worst_difference_from_cpu_of_peak"] = serde_json::json!(worst / peak);
        }
        out.insert(name.into(), case);
    }
    out.insert("elements".into(), serde_json::json!(seq.probe.element_positions_mm.len()));
    out.insert("events".into(), serde_json::json!(seq.events.len()));
    out.insert("channels_per_event".into(), serde_json::json!(seq.n_channels));
    out.insert("samples".into(), serde_json::json!(seq.n_samples));
    out.insert("threads".into(), serde_json::json!(rayon::current_num_threads()));
    out.insert("device".into(), serde_json::json!(args.device));
    out.insert("frame_interval_ms".into(), serde_json::json!(interval_ms));
    let (keep, cost, budget) = auto_aperture.expect("the cases hold the whole aperture's cube");
    let auto = if keep { ReceiveAperture::All } else { ReceiveAperture::BUDGET };
    out.insert("auto_aperture".into(), serde_json::json!({"chooses": auto.to_string(), "whole_aperture_core_ms": cost, "budget_core_ms": budget}));
    println!("{}", serde_json::to_string_pretty(&serde_json::Value::Object(out))?);
    Ok(())
}

/// The grid a `--grid` spec names (all in mm, probe frame).
fn grid_from_spec(spec: &str, seq: &SequenceDescriptor, b: &wire::config::Beamform, aperture: ReceiveAperture, depth_mm: f64) -> Result<Grid, String> {
    let nums = |t: &str| -> Result<Vec<f64>, String> {
        t.split([',', ':']).map(|x| x.trim().parse::<f64>().map_err(|_| format!("--grid {spec:?}: {x:?} is not a number"))).collect()
    };
    if spec == "view" {
        return Ok(grids::locate_view(seq, 0, b, depth_mm));
    }
    if let Some(c) = spec.strip_prefix("tracking:") {
        let c = nums(c)?;
        let [x, y, z] = <[f64; 3]>::try_from(c).map_err(|_| format!("--grid {spec:?}: tracking:X,Y,Z, the cube's centre"))?;
        return Ok(grids::tracking_cube(seq, 0, b, aperture, wire::ProbeMm([x, y, z])));
    }
    let (ranges, spacing) = spec.split_once('@').ok_or_else(|| format!("--grid {spec:?}: expected view, tracking:X,Y,Z or X0:X1,Y0:Y1,Z0:Z1@SPACING"))?;
    let v = nums(ranges)?;
    let spacing: f64 = spacing.trim().parse().map_err(|_| format!("--grid {spec:?}: the spacing after @ is not a number"))?;
    if v.len() != 6 || !(spacing.is_finite() && (0.01..=5.0).contains(&spacing)) {
        return Err(format!("--grid {spec:?}: six bounds and a spacing in [0.01, 5] mm"));
    }
    if v[1] <= v[0] || v[3] <= v[2] || v[5] <= v[4] {
        return Err(format!("--grid {spec:?}: each range must go from low to high"));
    }
    let g = Grid::spanning(wire::ProbeMm([v[0], v[2], v[4]]), wire::ProbeMm([v[1], v[3], v[5]]), spacing);
    if g.len() > 200_000_000 {
        return Err(format!("--grid {spec:?}: {} voxels is more than 2e8", g.len()));
    }
    Ok(g)
}

fn volume_from_files(args: VolumeArgs) -> Result<(), Box<dyn std::error::Error>> {
    let b = wire::config::Beamform {
        kernel: args.kernel,
        contrast: args.contrast,
        beamformer: args.beamformer,
        interpolation: args.interpolation,
        envelope_fwhm_mm: args.envelope_fwhm_mm,
        threads: args.threads,
        aperture: args.aperture,
        device: args.device,
        ..Default::default()
    };
    let (seq_path, out) = (args.sequence.display(), &args.out);
    let seq: SequenceDescriptor = serde_json::from_str(&std::fs::read_to_string(&args.sequence).map_err(|e| format!("{seq_path}: {e}"))?)
        .map_err(|e| format!("{seq_path}: not a sequence descriptor: {e}"))?;
    let expected = [seq.events.len(), seq.n_channels as usize, seq.n_samples as usize];
    let check = |path: &Path, shape: Vec<usize>| -> Result<(), String> {
        if shape != expected {
            return Err(format!("{}: shape {shape:?}, but the sequence reads {expected:?} (events, channels, samples)", path.display()));
        }
        Ok(())
    };
    let mut params = BeamformParams::from_config(&b)?;
    // clap lets through one of --rf and --iq, --iq with --demodulation-hz.
    let data = match (&args.rf, args.iq.as_ref().zip(args.demodulation_hz)) {
        (Some(p), None) => {
            let (rf, shape) = formats::read_npy_i16(p)?;
            check(p, shape)?;
            ChannelData::Rf(rf)
        }
        (None, Some((p, f))) => {
            let (iq, shape) = formats::read_npy_iq(p)?;
            check(p, shape)?;
            params.input = Input::Iq { demodulation_hz: f };
            ChannelData::Iq(iq)
        }
        _ => return Err("--rf RF.npy, or --iq IQ.npy with --demodulation-hz HZ: give one".into()),
    };
    let depth_mm = (seq.t0_s + seq.n_samples as f64 / seq.sampling_frequency_hz) * seq.speed_of_sound_m_s * 1e3 / 2.0;
    let grid = grid_from_spec(&args.grid, &seq, &b, params.aperture, depth_mm)?;
    if args.complex && out.extension().is_none_or(|e| e != "npy") {
        return Err(format!("--out {}: --complex writes NumPy; name a .npy file", out.display()).into());
    }
    let plan = BeamformPlan::new(&seq, grid, &params)?;
    let mut scratch = plan.scratch();
    let channels = match &data {
        ChannelData::Rf(rf) => Channels::Rf(rf),
        ChannelData::Iq(iq) => Channels::Iq(iq),
    };
    let dims = grid.dims_usize();
    let t0 = now_ns();
    let ms = if args.complex {
        let mut volume = vec![[0f32; 2]; grid.len()];
        plan.beamform_complex(channels, &mut scratch, &mut volume)?;
        let ms = (now_ns() - t0) as f64 * 1e-6;
        formats::write_npy_iq(out, volume.as_flattened(), &dims)?;
        ms
    } else {
        let mut volume = vec![0f32; grid.len()];
        match channels {
            Channels::Rf(rf) => plan.beamform(rf, &mut scratch, &mut volume)?,
            Channels::Iq(iq) => plan.beamform_iq(iq, &mut scratch, &mut volume)?,
        }
        let ms = (now_ns() - t0) as f64 * 1e-6;
        formats::write_nifti(out, &formats::Volume { data: volume, dims, spacing_mm: grid.spacing_mm, origin_mm: grid.origin_mm.0 })?;
        ms
    };
    // Complex voxels are the delay-and-sum whatever --beamformer says.
    let voxels = if args.complex { "complex delay-and-sum" } else { b.beamformer.name() };
    println!(
        "{}",
        serde_json::json!({"out": out, "dims": dims, "spacing_mm": grid.spacing_mm, "origin_mm": grid.origin_mm.0, "kernel": plan.engine().name(), "adapter": plan.adapter(), "beamformer": voxels, "interpolation": b.interpolation, "beamform_ms": ms})
    );
    Ok(())
}

/// Channel data read from a file.
enum ChannelData {
    Rf(Vec<i16>),
    Iq(Vec<f32>),
}

/// Left in the run folder by a beamformer whose GPU failed (lost, a
/// driver error, out of memory): the beamformers restarted after it in
/// this run use the CPU.
const GPU_FAILED_FILE: &str = "beamform-gpu-failed.json";

/// One line per beamformer process that planned a tracking volume: which
/// engine and adapter ran from when (the report's `beamformers`).
const ENGINES_FILE: &str = "beamform-engines.jsonl";

/// When the stage's arguments ask it to lose its GPU on purpose
/// (`--inject-fault gpu-lost@SECONDS`, not again after a restart);
/// any other argument is refused.
fn gpu_loss_after(args: &[String]) -> Result<Option<Duration>, String> {
    match args {
        [] => Ok(None),
        [flag, spec] if flag == "--inject-fault" => {
            let seconds = spec.strip_prefix("gpu-lost@").and_then(|s| s.parse::<f64>().ok()).filter(|s| s.is_finite() && *s >= 0.0);
            seconds
                .map(|s| Some(Duration::from_secs_f64(s)))
                .ok_or_else(|| format!("--inject-fault {spec:?}: the beamform stage's one fault is gpu-lost@SECONDS"))
        }
        _ => Err(format!("unknown arguments {args:?}: the beamform stage takes only --inject-fault gpu-lost@SECONDS")),
    }
}

fn run(ctx: RunContext) -> wire::run::StageResult {
    let cfg = &ctx.config.beamform;
    let mut params = BeamformParams::from_config(cfg)?;
    let gpu_loss = gpu_loss_after(&ctx.extra_args)?.filter(|_| !wire::run::restarted());
    if params.device != beamform::Device::Cpu
        && let Ok(why) = std::fs::read_to_string(ctx.path(GPU_FAILED_FILE))
    {
        ctx.log(format!("the GPU failed earlier in this run ({}): beamforming on the CPU; remove {GPU_FAILED_FILE} to try the GPU again", why.trim()));
        params.device = beamform::Device::Cpu;
    }
    let node = ctx.transport.node("beamform")?;
    let sequences = iox::sequence_service(&node)?.subscriber_builder().create()?;
    let rf = iox::rf_service(&node)?.subscriber_builder().create()?;
    let wake = iox::wakeup(&node, services::RF)?.listener_builder().create()?;
    let volume_service = iox::volume_service(&node)?;
    let notify = iox::wakeup(&node, services::VOLUME)?.notifier_builder().create()?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let on_rf = waitset.attach_notification(&wake)?;
    let _heartbeat = waitset.attach_interval(Duration::from_millis(100))?;
    ctx.ready()?;
    ctx.log(format!(
        "device {}, kernel {}, {} threads, beamformer {}, {} interpolation",
        params.device,
        params.kernel.name(),
        cfg.threads,
        cfg.beamformer,
        cfg.interpolation
    ));

    let mut stage = Stage {
        ctx: &ctx,
        sequences: &sequences,
        rf: &rf,
        wake: &wake,
        volume_service: &volume_service,
        notify: &notify,
        kind: if params.contrast == Contrast::AmplitudeModulation { VolumeKind::Contrast } else { VolumeKind::BMode },
        name: ShortName::new(&cfg.name),
        params,
        sequence: None,
        locating: None,
        tracking: None,
        volumes: 0,
        skipped: 0,
        gpu_loss: gpu_loss.map(|after| Instant::now() + after),
    };
    let mut failure: Option<StageError> = None;
    let result = iox::run_waitset(&waitset, |id| match stage.handle(id.has_event_from(&on_rf)) {
        Ok(()) => CallbackProgression::Continue,
        Err(e) => {
            failure = Some(e);
            CallbackProgression::Stop
        }
    });
    ctx.log(format!("{} volumes, {} RF frames overtaken", stage.volumes, stage.skipped));
    if let Some(f) = failure {
        // A failing GPU is the device's fault, not the frame's: the
        // beamformer restarted after this one uses the CPU.
        if let Some(BeamformError::Gpu(why)) = f.downcast_ref::<BeamformError>() {
            let record = serde_json::json!({"error": why, "after_volumes": stage.volumes});
            if let Err(e) = std::fs::write(ctx.path(GPU_FAILED_FILE), record.to_string()) {
                ctx.log(format!("cannot write {GPU_FAILED_FILE}: {e}"));
            }
        }
        return Err(f);
    }
    result?;
    Ok(())
}

type StageError = Box<dyn std::error::Error + Send + Sync>;

/// The tracking plan, its scratch, its publisher and its grid.
struct Tracking {
    plan: BeamformPlan,
    scratch: beamform::Scratch,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [f32], VolumeHeader>,
    grid: Grid,
}

/// The loop's ports and plans: everything one wake-up needs.
struct Stage<'a> {
    ctx: &'a RunContext,
    sequences: &'a iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ()>,
    rf: &'a iceoryx2::port::subscriber::Subscriber<ipc::Service, [i16], wire::RfHeader>,
    wake: &'a iceoryx2::port::listener::Listener<ipc::Service>,
    volume_service: &'a iox::PubSub<[f32], VolumeHeader>,
    notify: &'a iceoryx2::port::notifier::Notifier<ipc::Service>,
    params: BeamformParams,
    kind: VolumeKind,
    name: ShortName,
    sequence: Option<SequenceDescriptor>,
    /// The locating plan, made as soon as the descriptor is known (before
    /// the first frame, so that its cost does not land on the scanner's
    /// first frames).
    locating: Option<BeamformPlan>,
    /// Made once the landmark is found.
    tracking: Option<Tracking>,
    volumes: u64,
    /// RF frames overtaken by a newer one before they were beamformed.
    skipped: u64,
    /// When the injected fault loses the GPU, if one is due.
    #[cfg_attr(not(feature = "gpu"), allow(dead_code))]
    gpu_loss: Option<Instant>,
}

impl Stage<'_> {
    /// One wake-up: the descriptor until it is known, then the newest RF
    /// frame when the scanner published one.
    fn handle(&mut self, rf_published: bool) -> Result<(), StageError> {
        if self.sequence.is_none() && self.read_descriptors() {
            self.plan_locating()?;
        }
        if !rf_published {
            return Ok(());
        }
        let _ = self.wake.try_wait(|_| {});
        let newest = iox::newest(|| self.rf.receive(), &mut self.skipped).map_err(|e| format!("receiving RF: {e:?}"))?;
        match newest {
            Some(frame) => self.handle_frame(frame),
            None => Ok(()),
        }
    }

    /// Takes the newest descriptor in the service's history; true when it
    /// brought one.
    fn read_descriptors(&mut self) -> bool {
        let mut read = false;
        while let Ok(Some(s)) = self.sequences.receive() {
            match SequenceDescriptor::from_bytes(s.payload()) {
                Ok(d) => {
                    self.sequence = Some(d);
                    read = true;
                }
                Err(e) => self.ctx.log(format!("unreadable sequence descriptor: {e}")),
            }
        }
        read
    }

    /// The landmark-finding plan of the sequence. No progress is counted
    /// until the first volume: before its first piece of work a stage has
    /// the startup's time (the search takes seconds on a loaded machine).
    fn plan_locating(&mut self) -> Result<(), StageError> {
        let Some(seq) = &self.sequence else { return Ok(()) };
        let view = grids::locate_view(seq, self.params.event, &self.ctx.config.beamform, self.ctx.config.sequence.depth_mm);
        self.locating = Some(BeamformPlan::new(seq, view, &locating_params(&self.params))?);
        Ok(())
    }

    /// One RF frame: the tracking volume beamformed from it straight into
    /// a loaned sample, and published. A frame of a new sequence drops the
    /// plans; the first frame of a sequence finds the landmark and plans.
    fn handle_frame(&mut self, frame: iceoryx2::sample::Sample<ipc::Service, [i16], wire::RfHeader>) -> Result<(), StageError> {
        let h = *frame.user_header();
        if self.sequence.as_ref().map(|s| s.id) != Some(h.sequence_id) {
            // A frame of a sequence we do not know yet: its descriptor is in history.
            self.read_descriptors();
            if self.sequence.as_ref().map(|s| s.id) != Some(h.sequence_id) {
                self.ctx.log(format!("frame {}: no descriptor for sequence {:#x} yet", h.frame, h.sequence_id));
                return Ok(());
            }
            self.tracking = None;
            self.locating = None;
        }
        if self.tracking.is_none() {
            let seq = self.sequence.as_ref().expect("checked above");
            let (plan, grid) = plan_tracking(self.ctx, seq, &self.params, self.locating.take(), frame.payload())?;
            let publisher = self
                .volume_service
                .publisher_builder()
                .initial_max_slice_len(grid.len())
                .allocation_strategy(AllocationStrategy::Static)
                .create()
                .map_err(|e| format!("creating the volume publisher: {e:?}"))?;
            self.tracking = Some(Tracking { scratch: plan.scratch(), plan, publisher, grid });
            wire::run::progressed();
        }
        let t = self.tracking.as_mut().expect("planned above");
        #[cfg(feature = "gpu")]
        if let (Some(at), Some(gpu)) = (self.gpu_loss, t.plan.gpu())
            && Instant::now() >= at
        {
            self.ctx.log("injected fault: losing the GPU");
            gpu.gpu().lose();
            self.gpu_loss = None;
        }
        let mut sample = t.publisher.loan_slice_uninit(t.grid.len()).map_err(|e| format!("loaning a volume: {e:?}"))?;
        // SAFETY: beamform writes every voxel of the slice before it is sent.
        let out = unsafe { sample.payload_mut().assume_init_mut() };
        t.plan.beamform(frame.payload(), &mut t.scratch, out)?;
        *sample.user_header_mut() = VolumeHeader {
            frame: h.frame,
            t_acq_ns: h.t_acq_ns,
            t_beamformed_ns: now_ns(),
            probe_pose: h.probe_pose,
            grid: t.grid,
            kind: self.kind as u32,
            grid_epoch: 1,
            beamformer: self.name,
            truth: h.truth,
        };
        drop(frame);
        // SAFETY: initialised in full by beamform above.
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(|e| format!("publishing a volume: {e:?}"))?;
        let _ = self.notify.notify();
        self.volumes += 1;
        wire::run::progressed();
        Ok(())
    }
}

/// The landmark is found with every element, whatever the tracking
/// volume sums: it is looked for once, over a large view, on one thread
/// five steps nicer than the stage (the acquisition has begun: the
/// scanner's frames come first). Not under SCHED_IDLE: behind another job
/// on every core that thread got nothing, and the landmark was never found.
///
/// On a GPU only when it is hardware (`auto`): a software one (lavapipe)
/// takes seconds for the view the CPU forms in a tenth of one.
fn locating_params(params: &BeamformParams) -> BeamformParams {
    let device = if params.device == beamform::Device::Cpu { beamform::Device::Cpu } else { beamform::Device::Auto };
    BeamformParams { aperture: ReceiveAperture::All, threads: 1, idle_workers: false, workers_nicer_by: LOCATE_NICER_BY, device, ..params.clone() }
}

/// How much nicer than the stage the landmark's search runs.
const LOCATE_NICER_BY: i32 = 5;

/// The landmark and the aperture a beamformer before this one tracked in
/// this run, if any.
fn recorded_tracking(ctx: &RunContext) -> Option<(wire::ProbeMm, Option<ReceiveAperture>)> {
    let text = std::fs::read_to_string(ctx.path("tracking-grid.json")).ok()?;
    let record: serde_json::Value = serde_json::from_str(&text).ok()?;
    let c = record["landmark_probe_mm"].as_array()?;
    let v: Vec<f64> = c.iter().filter_map(|x| x.as_f64()).collect();
    let aperture = record["aperture"].as_str().and_then(|a| ReceiveAperture::parse(a).ok());
    (v.len() == 3 && v.iter().all(|x| x.is_finite())).then(|| (wire::ProbeMm([v[0], v[1], v[2]]), aperture))
}

/// Beamforms the first, larger volume, finds the landmark in it and plans
/// the tracking cube around it (recorded in `tracking-grid.json`).
fn plan_tracking(
    ctx: &RunContext,
    seq: &SequenceDescriptor,
    params: &BeamformParams,
    locating: Option<BeamformPlan>,
    rf: &[i16],
) -> Result<(BeamformPlan, Grid), Box<dyn std::error::Error + Send + Sync>> {
    let b = &ctx.config.beamform;
    let t0 = now_ns();
    // The frame interval in wall time (a world run slower than the clock
    // gives frames further apart): what "auto" weighs the whole aperture by.
    let interval_ms = 1e3 * ctx.config.run.time_scale / ctx.config.sequence.volume_rate_hz;
    // A beamformer restarted (or swapped in) during a run takes over the
    // tracking cube of the one before it (and, for "auto", its aperture):
    // the register stage's reference stays valid, and tracking resumes
    // without locating again.
    if let Some((centre, aperture)) = recorded_tracking(ctx) {
        let params = match (params.aperture, aperture) {
            (ReceiveAperture::Auto, Some(a)) => BeamformParams { aperture: a, ..params.clone() },
            _ => params.clone(),
        };
        let t = tracking::plan(seq, &params, b, centre, rf, interval_ms)?;
        ctx.log(format!(
            "tracking grid {:?} over aperture {} around the landmark at {:.2?} mm taken over from tracking-grid.json, {} kernel on {}",
            t.grid.dims,
            t.aperture,
            centre.0,
            t.plan.engine().name(),
            t.plan.adapter()
        ));
        record_engine(ctx, &t.plan, &params);
        return Ok((t.plan, t.grid));
    }
    let plan = match locating {
        Some(p) => p,
        None => BeamformPlan::new(seq, grids::locate_view(seq, params.event, b, ctx.config.sequence.depth_mm), &locating_params(params))?,
    };
    let view = *plan.grid();
    let mut scratch = plan.scratch();
    let mut volume = vec![0f32; view.len()];
    plan.beamform(rf, &mut scratch, &mut volume)?;
    let landmark = locate::find_landmark(&volume, &view)?;
    drop((plan, scratch, volume));
    let t = tracking::plan(seq, params, b, landmark.centre, rf, interval_ms)?;
    let grid = t.grid;
    let elements = beamform::aperture::elements(seq, t.aperture, [landmark.centre.0[0], landmark.centre.0[1]])?.len();
    let record = serde_json::json!({
        "landmark_probe_mm": landmark.centre.0,
        "contrast_db": landmark.contrast_db,
        "locate_grid": { "origin_mm": view.origin_mm.0, "spacing_mm": view.spacing_mm, "dims": view.dims },
        "tracking_grid": { "origin_mm": grid.origin_mm.0, "spacing_mm": grid.spacing_mm, "dims": grid.dims },
        "aperture": t.aperture.to_string(),
        "aperture_asked": params.aperture.to_string(),
        "elements": elements,
        "whole_aperture": t.whole_aperture_core_ms.map(|(cost, budget)| serde_json::json!({"core_ms": cost, "budget_core_ms": budget})),
        "locate_ms": (now_ns() - t0) as f64 * 1e-6,
    });
    std::fs::write(ctx.path("tracking-grid.json"), serde_json::to_string_pretty(&record)?)?;
    record_engine(ctx, &t.plan, params);
    let fell_back = if params.device == beamform::Device::Auto && t.plan.adapter() == "cpu" { " (auto: no hardware GPU found)" } else { "" };
    let timed = t
        .whole_aperture_core_ms
        .map_or(String::new(), |(cost, budget)| format!(" (auto: the whole aperture costs {cost:.1} core-ms a frame, against {budget:.1})"));
    ctx.log(format!(
        "landmark at {:.2?} mm ({:.1} dB above the median), tracking grid {:?} voxels of {:.2?} mm over aperture {} ({elements} elements){timed}, {} kernel on {}{fell_back}, planned in {:.0} ms",
        landmark.centre.0,
        landmark.contrast_db,
        grid.dims,
        grid.spacing_mm,
        t.aperture,
        t.plan.engine().name(),
        t.plan.adapter(),
        (now_ns() - t0) as f64 * 1e-6
    ));
    Ok((t.plan, grid))
}

/// Appends which engine and adapter this process tracks with to
/// [`ENGINES_FILE`] (a line is enough to lose on a full disk: the log
/// says it too).
fn record_engine(ctx: &RunContext, plan: &BeamformPlan, params: &BeamformParams) {
    use std::io::Write;
    let line = serde_json::json!({"t_ns": now_ns(), "device_asked": params.device, "engine": plan.engine().name(), "adapter": plan.adapter()});
    let written = std::fs::OpenOptions::new().create(true).append(true).open(ctx.path(ENGINES_FILE)).and_then(|mut f| writeln!(f, "{line}"));
    if let Err(e) = written {
        ctx.log(format!("cannot write {ENGINES_FILE}: {e}"));
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_tools_command_line_is_well_formed() {
        <super::Cli as clap::CommandFactory>::command().debug_assert();
    }

    #[test]
    fn a_grid_with_negative_bounds_is_a_value_not_an_option() {
        use clap::Parser;
        let cli =
            super::Cli::try_parse_from(["beamform", "volume", "--rf", "rf.npy", "--sequence", "s.json", "--grid", "-6:6,-6:6,19:31@0.4", "--out", "v.nii"])
                .unwrap();
        let super::Tool::Volume(args) = cli.tool else { panic!("not volume") };
        assert_eq!(args.grid, "-6:6,-6:6,19:31@0.4");
        assert_eq!((args.kernel, args.threads, args.envelope_fwhm_mm), (beamform::Kernel::Auto, 2, 0.4));
    }

    #[test]
    fn the_stage_takes_only_a_gpu_loss_to_inject_and_refuses_anything_else() {
        let args = |a: &[&str]| super::gpu_loss_after(&a.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        assert_eq!(args(&[]), Ok(None));
        assert_eq!(args(&["--inject-fault", "gpu-lost@2.5"]), Ok(Some(std::time::Duration::from_millis(2500))));
        for bad in [&["--inject-fault", "gpu-lost@-1"][..], &["--inject-fault", "nan@2"], &["--inject-fault"], &["--fast"]] {
            let e = args(bad).unwrap_err();
            assert!(e.contains("gpu-lost@SECONDS"), "{bad:?}: {e}");
        }
    }
}
