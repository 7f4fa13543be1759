//! The pipeline file: its Rust types are its manual.
//!
//! Every field has a default, so a pipeline file holds only what it changes.
//! Unknown keys are refused. [`Pipeline::validate`] checks every range and
//! cross-field rule before anything starts; the supervisor adds the file name
//! and line to what it reports. The supervisor writes the resolved pipeline
//! (every default filled in, every override applied) to the run folder, and
//! each stage reads that file, so all processes of a run see the same values.

use serde::{Deserialize, Serialize};

/// A whole pipeline: what to simulate, how to process it, which processes run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Pipeline {
    pub run: Run,
    pub probe: Probe,
    pub sequence: Sequence,
    pub scanner: Scanner,
    pub phantom: Phantom,
    pub motion: Motion,
    pub beamform: Beamform,
    pub register: Register,
    pub tracking: Tracking,
    pub robot: Robot,
    pub safety: Safety,
    pub record: Record,
    pub replay: Replay,
    pub stages: Stages,
}

/// `[record]`: every acquired frame to disk, during the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Record {
    /// Record the channel data (`rf.bin`, `rf-index.csv`) and the bubbles'
    /// truth (`truth-bubbles.csv`). Default true.
    pub enabled: bool,
    /// Stop recording after this many GB of channel data, as if the disk
    /// were full (everything recorded before stays intact and indexed; what
    /// happens next is `when_full`); 0: no cap. The supervisor warns at the
    /// start when the disk's free space will not hold the recording (this
    /// cap, or the sequence's data rate times the duration). Default 0.
    pub max_gb: f64,
    /// What a full disk (or `max_gb`) does to the run: "keep-tracking" (the
    /// default): the recording stops cleanly, acquisition and tracking go
    /// on unrecorded, and the event says from which frame; "end-run": the
    /// run ends cleanly (exit 0), the report says why.
    pub when_full: WhenFull,
}

impl Default for Record {
    fn default() -> Self {
        Record { enabled: true, max_gb: 0.0, when_full: WhenFull::KeepTracking }
    }
}

/// What a full recording disk does to the run (`record.when_full`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WhenFull {
    /// Acquisition and tracking go on, unrecorded.
    KeepTracking,
    /// The run ends cleanly.
    EndRun,
}

/// `[replay]`: publish a recording instead of simulating, so every later
/// stage runs on recorded data as on live data.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Replay {
    /// A run folder (or an `acquire export` folder) to replay; "" (the
    /// default) simulates.
    pub from: String,
    /// Frames per second; 0 (the default): the recorded rate.
    pub rate_hz: f64,
}

/// `[run]`: how long, where to, which random draw.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Run {
    /// Acquisition length in seconds; the run acquires exactly
    /// `duration_s * sequence.volume_rate_hz` frames. Default 20, example 70.
    pub duration_s: f64,
    /// Folder in which each run makes its own folder `<name>-<date>-<time>`
    /// (`supervisor start --out DIR` names the run folder itself).
    /// Default "runs".
    pub out_dir: String,
    /// Name of the run, used in its folder name. Default "run".
    pub name: String,
    /// Seed of every random draw of the simulation (scatterers, noise).
    /// Default 1.
    pub seed: u64,
    /// The simulated world runs this many times slower than the wall clock:
    /// the scanner acquires `sequence.volume_rate_hz / time_scale` frames
    /// per wall second, each simulated (stage, bubbles, pulses) and stamped
    /// (`t_s`) at its world time, so a recording holds the full volume rate
    /// of the world. The arm and the processing run in wall time and see the
    /// world move that much slower: tracking figures of such a run flatter
    /// the loop. What a machine too small for the data rate records every
    /// frame with. Default 1 (real time).
    pub time_scale: f64,
    /// Seconds a stage may take to report ready. Default 30.
    pub startup_timeout_s: f64,
    /// Seconds between SIGTERM and SIGKILL when stopping a stage. Default 3.
    pub stop_timeout_s: f64,
    /// iceoryx2 file prefix of the run. Empty (the default): the supervisor
    /// makes one unique to the run and writes it into the resolved pipeline.
    pub iox_prefix: String,
    /// iceoryx2 root folder of the run. Empty (the default): set by the
    /// supervisor, under the system's temporary folder.
    pub iox_root: String,
    /// Every stage sends a heartbeat this often, ms. Default 10.
    pub heartbeat_ms: f64,
    /// A running stage without a heartbeat for this long is hung (stopped,
    /// frozen): the supervisor kills it and its restart policy applies, ms.
    /// Default 100.
    pub hang_timeout_ms: f64,
    /// A ready stage whose loop handled nothing for this long while the
    /// stage before it did (a deadlock: heartbeats go on, work does not) is
    /// killed, and its restart policy applies, ms (before its first piece
    /// of work, which it may spend planning, `startup_timeout_s`). Default
    /// 1000.
    pub stall_timeout_ms: f64,
    /// A stage that is silent or stalled but waiting for a CPU (a thread
    /// runnable, none stopped, and it ran less than it waited or a quarter
    /// of the time: other work on the machine holds it back) is not taken
    /// for hung until it has waited this long, ms. Default 5000.
    pub starved_timeout_ms: f64,
}

impl Default for Run {
    fn default() -> Self {
        Run {
            duration_s: 20.0,
            out_dir: "runs".into(),
            name: "run".into(),
            seed: 1,
            time_scale: 1.0,
            startup_timeout_s: 30.0,
            stop_timeout_s: 3.0,
            iox_prefix: String::new(),
            iox_root: String::new(),
            heartbeat_ms: 10.0,
            hang_timeout_ms: 100.0,
            stall_timeout_ms: 1000.0,
            starved_timeout_ms: 5000.0,
        }
    }
}

/// `[probe]`: the matrix array.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Probe {
    /// "vermon-1024": the paper's probe, 32 columns x 35 rows at 0.3 mm of
    /// which rows 8, 17 and 26 are blank (1024 active elements in four
    /// blocks of 32 x 8, 9.6 x 10.5 mm). "matrix": a full `columns x rows`
    /// grid at `pitch_mm`. Default "vermon-1024".
    pub preset: String,
    /// A probe file (TOML or JSON: element positions and size, frequency,
    /// optionally the multiplexer's sub-apertures and the AM halves; see
    /// `acquire::probe::ProbeFile`). When set it replaces the preset.
    /// Default "" (the preset).
    pub file: String,
    /// Elements along x (lateral) of "matrix". Default 32.
    pub columns: u32,
    /// Elements along y (elevational) of "matrix". Default 32.
    pub rows: u32,
    /// Element pitch of "matrix", mm ("vermon-1024" is 0.3). Default 0.3.
    pub pitch_mm: f64,
    /// Element width as a share of the pitch (kerf = the rest). Default 0.9.
    pub fill_factor: f64,
    /// Transmit centre frequency, MHz. Default 7.8.
    pub centre_frequency_mhz: f64,
    /// -6 dB fractional bandwidth of the two-way pulse. Default 0.7.
    pub fractional_bandwidth: f64,
}

impl Default for Probe {
    fn default() -> Self {
        Probe {
            preset: "vermon-1024".into(),
            file: String::new(),
            columns: 32,
            rows: 32,
            pitch_mm: 0.3,
            fill_factor: 0.9,
            centre_frequency_mhz: 7.8,
            fractional_bandwidth: 0.7,
        }
    }
}

/// `[sequence]`: what is fired and how it is sampled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Sequence {
    /// "am": the paper's amplitude-modulation sequence, for each receive
    /// sub-aperture one unsteered plane wave from half A, from the full
    /// aperture, from half B, back to back. "bmode": the full aperture only,
    /// once per sub-aperture. Default "am".
    pub kind: String,
    /// Volumes per second, held from absolute deadlines. Default 85.
    pub volume_rate_hz: f64,
    /// Imaging depth, mm: where each channel's record ends. Default 45.
    pub depth_mm: f64,
    /// Depth at which each channel's record starts, mm: a receive window
    /// (`receive_start_mm` to `depth_mm`) that keeps only the echoes of the
    /// depths of interest cuts the data rate. Default 0 (from the face).
    pub receive_start_mm: f64,
    /// Time between transmits as a multiple of the round trip to
    /// `pulse_interval_depth_mm` (the paper: 4, against reverberation).
    /// Default 4.
    pub pulse_interval_round_trips: f64,
    /// Depth whose round trip sets the pulse interval, mm. Default 45.
    pub pulse_interval_depth_mm: f64,
    /// Sampling frequency as a multiple of the centre frequency. Default 4.
    pub sampling_factor: f64,
    /// Speed of sound, m/s. Default 1540.
    pub speed_of_sound_m_s: f64,
}

impl Default for Sequence {
    fn default() -> Self {
        Sequence {
            kind: "am".into(),
            volume_rate_hz: 85.0,
            depth_mm: 45.0,
            receive_start_mm: 0.0,
            pulse_interval_round_trips: 4.0,
            pulse_interval_depth_mm: 45.0,
            sampling_factor: 4.0,
            speed_of_sound_m_s: 1540.0,
        }
    }
}

impl Sequence {
    /// Transmit events per volume for `sub_apertures` receive sub-apertures.
    pub fn events_per_volume(&self, sub_apertures: u32) -> u32 {
        sub_apertures * if self.kind == "am" { 3 } else { 1 }
    }

    /// Time between two transmits, s.
    pub fn pulse_interval_s(&self) -> f64 {
        self.pulse_interval_round_trips * 2.0 * self.pulse_interval_depth_mm * 1e-3 / self.speed_of_sound_m_s
    }
}

/// `[scanner]`: the receive chain.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scanner {
    /// Receive channels of the scanner. A probe with more elements is read
    /// through a multiplexer, one sub-aperture of this many elements per
    /// transmit (the paper: 256 channels, 4 sub-apertures of 32 x 8).
    /// Default 256.
    pub channels: u32,
    /// Thermal noise on every channel sample, RMS, in dB relative to the
    /// strongest landmark echo of the first frame. Default -30.
    pub channel_noise_db: f64,
    /// The strongest landmark echo of the first frame is scaled to this
    /// share of the i16 full scale (the receive gain, then held). Default 0.25.
    pub peak_fraction_of_full_scale: f64,
    /// Time from a volume's acquisition to its channel data being in host
    /// memory (the scanner's link), ms: each frame is published this long
    /// after its acquisition time. Default 1.
    pub transfer_ms: f64,
    /// Frames the scanner's buffer holds: a frame is lost (a skipped
    /// deadline) only when it could not be delivered within this many frame
    /// intervals of its time, as a real scanner drops frames only when its
    /// ring buffer overflows. Later than half an interval counts as late.
    /// Default 32 (0.38 s at 85 Hz; the paper's scanner held the whole
    /// acquisition): with every frame recorded, the disk's writeback on two
    /// cores now and then holds the simulation up for more than the 8
    /// intervals (94 ms) this was before.
    pub buffer_frames: u32,
    /// Amplitude modulation: the full transmit's tissue echo is synthesised
    /// as the sum of the two halves' (tissue is linear and the interleaved
    /// halves together are the full aperture), each half at its own firing
    /// time; bubbles get all three transmits exactly. Two thirds of the
    /// synthesis work. It leaves out, from the full transmit only, the
    /// tissue's motion between the pulses to second order (about -51 dB of
    /// each echo at 5 mm/s, 20 dB under the default channel noise;
    /// `acquire/src/synth.rs`). false: the full transmit's tissue at its
    /// own firing time too. Default true.
    pub full_transmit_from_halves: bool,
}

impl Default for Scanner {
    fn default() -> Self {
        Scanner {
            channels: 256,
            channel_noise_db: -30.0,
            peak_fraction_of_full_scale: 0.25,
            transfer_ms: 1.0,
            buffer_frames: 32,
            full_transmit_from_halves: true,
        }
    }
}

/// `[phantom]`: point scatterers in the phantom's own frame, which the stage
/// moves. At the start the phantom frame coincides with the probe frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Phantom {
    /// "crossed-channels": the landmark on its support and the `channels`,
    /// with microbubbles flowing in them, in weakly scattering hydrogel.
    /// "landmark": the landmark in hydrogel, no channels. Default
    /// "crossed-channels".
    pub preset: String,
    /// A phantom file (TOML or JSON) with the keys of this section (all
    /// optional, defaults as here); it replaces the section. Default "".
    pub file: String,
    /// Diameter of the hyperechoic landmark ball, mm. Default 1.0.
    pub landmark_diameter_mm: f64,
    /// Landmark centre at the start, probe frame, mm. Default [0, 0, 25].
    pub landmark_position_mm: [f64; 3],
    /// Scatterers inside the ball. Default 120.
    pub landmark_scatterers: u32,
    /// Height of the printed support the ball sits on (a thin post below
    /// it, weakly echoic), mm; 0: none. Default 3.
    pub support_height_mm: f64,
    /// Background (speckle) scatterers per mm^3. Default 0.1.
    pub speckle_per_mm3: f64,
    /// Reflectivity of a background scatterer relative to a ball scatterer.
    /// Default 0.05 (weak speckle).
    pub speckle_amplitude: f64,
    /// Attenuation, dB/(MHz cm). Default 0.17 (5% acrylamide hydrogel).
    pub attenuation_db_mhz_cm: f64,
    /// The channels of "crossed-channels". Default: two wall-less 180 um
    /// channels 30 mm long, crossing 2 mm below the landmark at +-30
    /// degrees from the lateral axis, 0.25 mm apart in depth where they
    /// cross, 1.5 uL/min each.
    pub channels: Vec<FlowChannel>,
    /// Microbubbles per mL in the channels. Default 5e4 (about 1.3 per mm
    /// of a 180 um channel: sparse enough to localise one by one; the
    /// paper's 1e7 per mL is about 250 per mm).
    pub bubbles_per_ml: f64,
    /// A bubble's linear echo relative to a ball scatterer. Default 0.3.
    pub bubble_amplitude: f64,
    /// A bubble's quadratic response relative to its linear one at full
    /// transmit pressure: what amplitude modulation keeps (half of it
    /// survives full - (A + B)). Default 1.0.
    pub bubble_nonlinearity: f64,
    /// Extra point scatterers, each `[x, y, z, reflectivity]` in the
    /// phantom frame, mm. Default none.
    pub points: Vec<[f64; 4]>,
}

/// One straight, wall-less channel with Poiseuille flow.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowChannel {
    /// Centre of the channel at the start, phantom frame, mm.
    pub centre_mm: [f64; 3],
    /// Direction of flow (normalised on use).
    pub direction: [f64; 3],
    pub length_mm: f64,
    pub diameter_mm: f64,
    /// Volume flow, uL/min.
    pub flow_ul_min: f64,
}

impl Default for Phantom {
    fn default() -> Self {
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let channel = |z: f64, dir: [f64; 3]| FlowChannel { centre_mm: [0.0, 0.0, z], direction: dir, length_mm: 30.0, diameter_mm: 0.18, flow_ul_min: 1.5 };
        Phantom {
            preset: "crossed-channels".into(),
            file: String::new(),
            landmark_diameter_mm: 1.0,
            landmark_position_mm: [0.0, 0.0, 25.0],
            landmark_scatterers: 120,
            support_height_mm: 3.0,
            speckle_per_mm3: 0.1,
            speckle_amplitude: 0.05,
            attenuation_db_mhz_cm: 0.17,
            channels: vec![channel(26.875, [c, s, 0.0]), channel(27.125, [c, -s, 0.0])],
            bubbles_per_ml: 5e4,
            bubble_amplitude: 0.3,
            bubble_nonlinearity: 1.0,
            points: Vec::new(),
        }
    }
}

impl Phantom {
    /// The physical checks of a phantom (its own or a file's), each broken
    /// rule reported as (key, expected, found).
    pub fn check_geometry(&self, fail: &mut dyn FnMut(&str, String, String)) {
        let r = 0.5 * self.landmark_diameter_mm;
        if !(self.landmark_position_mm[2] - r > 0.5) {
            fail(
                "landmark_position_mm",
                format!("a ball below the probe face: depth above {:.2} mm (radius + 0.5 mm)", r + 0.5),
                format!("{:?}", self.landmark_position_mm),
            );
        }
        for (i, ch) in self.channels.iter().enumerate() {
            let n = ch.direction.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !(n.is_finite() && n > 1e-9) {
                fail(&format!("channels[{i}].direction"), "a non-zero vector".into(), format!("{:?}", ch.direction));
                continue;
            }
            if !(ch.diameter_mm > 0.0 && ch.diameter_mm <= 10.0 && ch.length_mm > 0.0 && ch.length_mm <= 500.0) {
                fail(
                    &format!("channels[{i}]"),
                    "a diameter in (0, 10] mm and a length in (0, 500] mm".into(),
                    format!("{} mm, {} mm", ch.diameter_mm, ch.length_mm),
                );
            }
            if !(ch.flow_ul_min >= 0.0 && ch.flow_ul_min <= 1e4) {
                fail(&format!("channels[{i}].flow_ul_min"), "a flow in [0, 1e4] uL/min".into(), ch.flow_ul_min.to_string());
            }
            let end_z = [-0.5, 0.5].map(|s| ch.centre_mm[2] + s * ch.length_mm * ch.direction[2] / n);
            if end_z.iter().any(|z| !(*z - 0.5 * ch.diameter_mm > 0.0)) {
                fail(
                    &format!("channels[{i}]"),
                    "a channel below the probe face (both ends deeper than its radius)".into(),
                    format!("ends at depths {:.2} and {:.2} mm", end_z[0], end_z[1]),
                );
            }
        }
        if !(self.bubbles_per_ml >= 0.0 && self.bubbles_per_ml <= 1e9) {
            fail("bubbles_per_ml", "a concentration in [0, 1e9] per mL".into(), self.bubbles_per_ml.to_string());
        }
        for (key, v) in
            [("bubble_amplitude", self.bubble_amplitude), ("bubble_nonlinearity", self.bubble_nonlinearity), ("support_height_mm", self.support_height_mm)]
        {
            if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                fail(key, "a value in [0, 100]".into(), v.to_string());
            }
        }
        for (i, p) in self.points.iter().enumerate() {
            if !p.iter().all(|v| v.is_finite()) || p[2] <= 0.0 {
                fail(&format!("points[{i}]"), "a point below the probe face (z > 0) with a finite reflectivity".into(), format!("{p:?}"));
            }
        }
    }
}

/// A direction of stage motion: a name or a vector (normalised on use).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Direction {
    /// "lateral" (+x), "elevational" (+y), "axial" (+z) or "arbitrary"
    /// (the diagonal of the lateral-elevational plane).
    Named(String),
    /// Any world-frame vector, e.g. `[1.0, 0.5, 0.2]`.
    Vector([f64; 3]),
}

impl Direction {
    /// The unit vector, or `None` for an unknown name or a zero vector.
    pub fn unit(&self) -> Option<[f64; 3]> {
        let v = match self {
            Direction::Named(n) => match n.as_str() {
                "lateral" => [1.0, 0.0, 0.0],
                "elevational" => [0.0, 1.0, 0.0],
                "axial" => [0.0, 0.0, 1.0],
                "arbitrary" => [1.0, 1.0, 0.0],
                _ => return None,
            },
            Direction::Vector(v) => *v,
        };
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        (n.is_finite() && n > 1e-9).then(|| [v[0] / n, v[1] / n, v[2] / n])
    }
}

/// `[motion]`: how the translation stage moves the phantom.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Motion {
    /// "constant" (round trips at `speed_mm_s`), "steps" (the paper's five
    /// round trips at 1, 2, 3, 4, 5 mm/s), "mix" (`round_trips` round trips
    /// alternating 4 and 2 mm/s), "sine" (breathing-like, see `amplitude_mm`,
    /// `period_s`), "csv" (a recorded trace, see `csv`) or "none". Default
    /// "constant".
    pub profile: String,
    /// Direction of travel. Default "lateral".
    pub direction: Direction,
    /// Cruise speed of "constant", mm/s. Default 5.
    pub speed_mm_s: f64,
    /// Travel of one leg of a round trip, mm. Default 20.
    pub range_mm: f64,
    /// Acceleration and deceleration of every ramp, mm/s^2. Default 3.
    pub accel_mm_s2: f64,
    /// Rest before the stage starts, s. Default 1.
    pub start_delay_s: f64,
    /// Round trips of "constant" and "mix". Default 1.
    pub round_trips: u32,
    /// Amplitude of "sine", mm: the stage moves `A (1 - cos(2 pi t / T))`,
    /// from rest over twice the amplitude. Default 10.
    pub amplitude_mm: f64,
    /// Period of "sine", s. Default 4 (breathing).
    pub period_s: f64,
    /// Periods of "sine"; 0 runs until the acquisition ends. Default 0.
    pub cycles: u32,
    /// The trace of "csv": a file with columns `t_s, x_mm, y_mm, z_mm`
    /// (world frame; displacement relative to its first row), interpolated
    /// with continuous velocity; a recorded breathing trace replays as it
    /// was. From `start_delay_s` the stage ramps up (at `accel_mm_s2`) to
    /// the first row's velocity, plays the trace, then brakes at the same
    /// rate and holds, so a trace may start and end in motion; only the
    /// trace's own rows are judged against `max_speed_mm_s` and
    /// `max_accel_mm_s2`. Default "".
    pub csv: String,
    /// Speed limit of the stage, mm/s: a profile above it is refused. Default 30.
    pub max_speed_mm_s: f64,
    /// Acceleration limit of the stage, mm/s^2. Default 100.
    pub max_accel_mm_s2: f64,
}

impl Default for Motion {
    fn default() -> Self {
        Motion {
            profile: "constant".into(),
            direction: Direction::Named("lateral".into()),
            speed_mm_s: 5.0,
            range_mm: 20.0,
            accel_mm_s2: 3.0,
            start_delay_s: 1.0,
            round_trips: 1,
            amplitude_mm: 10.0,
            period_s: 4.0,
            cycles: 0,
            csv: String::new(),
            max_speed_mm_s: 30.0,
            max_accel_mm_s2: 100.0,
        }
    }
}

/// `[beamform]`: the tracking volume and how it is formed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Beamform {
    /// Voxel size of the tracking volume, mm. Default 0.4 (two wavelengths).
    pub voxel_mm: f64,
    /// Edge of the tracking cube, mm, centred on the landmark (laterally a
    /// whole number of the lattice kernel's 8-voxel tiles). Default 7.2: on
    /// the lattice 24 x 24 x 18 voxels, whose estimate errs as little as the
    /// paper's 12.4 mm cube's at a third of the work (docs/BENCHMARKS.md,
    /// the tracking-volume table); its registration captures motions of up
    /// to about 2.9 mm from the reference (phase correlation's reach, about
    /// 40 % of the volume).
    pub tracking_size_mm: f64,
    /// Extent of the first, larger volume in which the landmark is found:
    /// lateral, elevational, depth, mm. Default [20, 20, 45].
    pub locate_size_mm: [f64; 3],
    /// Shallowest depth of the locating volume, mm. Default 3.
    pub locate_min_depth_mm: f64,
    /// Length in depth (full width at half maximum) of the envelope of one
    /// scatterer in the tracking volume, mm: the channel data are
    /// band-limited to it so that the 0.4 mm depth step samples a smooth image
    /// (the full band's envelope is about 0.12 mm long, and a registration on
    /// it undersampled finds false optima a fraction of a voxel apart). 0:
    /// the full band. Default 0.4.
    pub envelope_fwhm_mm: f64,
    /// Receive f-number along x (lateral). Default 1.0.
    pub f_number_lateral: f64,
    /// Receive f-number along y (elevational). Default 1.0.
    pub f_number_elevational: f64,
    /// Worker threads; 0 uses every core. Default 2.
    pub threads: u32,
    /// Put the tracking volume's lateral voxels on the element lattice
    /// (spacing = the element pitch, 0.3 mm, finer than `voxel_mm`), where
    /// voxel-element pairs share delays and the lattice kernel runs several
    /// times faster. With `false`, the volume is `voxel_mm` in every
    /// direction. Depth spacing is `voxel_mm` either way. Default true.
    pub lattice: bool,
    /// "auto" (the lattice kernel when the grid is on the lattice, else the
    /// fastest column kernel the CPU runs), "lattice", "avx2" or "portable".
    /// Default "auto".
    pub kernel: String,
    /// Name this beamformer signs its volumes with. Default "das".
    pub name: String,
    /// Run the beamforming threads under SCHED_IDLE (see
    /// `beamform::BeamformParams::idle_workers`): they then get only CPU time
    /// nothing else on the machine wants, so any other job starves them.
    /// Default false: the stage's niceness puts the loop below the scanner
    /// and above other work (`stages.beamform.nice`), and the tracking
    /// volume fits its budget (`beamform.aperture`).
    pub idle_workers: bool,
    /// What the volumes show: "bmode" (the full transmits: what tracking
    /// registers) or "am" (amplitude-modulation contrast, full - (half A +
    /// half B): the bubbles; needs sequence.kind = "am"). Default "bmode".
    pub contrast: String,
    /// "das" (delay-and-sum: the envelope) or "cov" (the covariance-to-
    /// variance coherence beamformer: the envelope weighted by how coherent
    /// the delayed channels are; narrower points, darker clutter, about
    /// twice the time). Default "das".
    pub beamformer: String,
    /// How the channel data are read between samples: "linear" (at 4
    /// samples a period) or "sinc" (upsampled 4 times by a windowed sinc
    /// first: a 16-fold smaller interpolation error, a 4 times longer
    /// window of samples). Default "linear".
    pub interpolation: String,
    /// The receive aperture the tracking volume is summed over (see
    /// [`ReceiveAperture`]): "all" (every element), "block:CxR" (the C x R
    /// elements under the landmark), "sparse:N" (every Nth element along
    /// each axis, the volume's lateral voxels N pitches apart),
    /// "sub-aperture:K" (the elements of the multiplexer's sub-aperture K)
    /// or "auto": the whole aperture where one tracking volume costs at most
    /// a quarter of the machine's CPU per frame interval (timed on the first
    /// frame, on the stage's threads; a machine of 16 cores runs it at
    /// 85 Hz), else "block:16x16", whose estimate errs (p99) within 0.01 mm
    /// of the whole aperture's at a quarter of the work (docs/BENCHMARKS.md,
    /// the tracking-volume table). The landmark is always found with every
    /// element. Default "auto".
    pub aperture: String,
}

/// Which elements a volume is summed over (`beamform.aperture`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReceiveAperture {
    /// Every element of the probe.
    All,
    /// Every `step`th element along each lattice axis: a sparse array of
    /// the whole aperture's extent, 1/step^2 of its elements.
    Sparse { step: u32 },
    /// The elements of the multiplexer's sub-aperture `k` (one receive
    /// event's channels).
    SubAperture(u32),
    /// The `columns` x `rows` block of elements under the volume's centre
    /// (the landmark).
    Block { columns: u32, rows: u32 },
    /// The whole aperture when it fits the stage's time, else the
    /// budgeted default ([`ReceiveAperture::BUDGET`]).
    Auto,
}

impl ReceiveAperture {
    /// What "auto" falls back to on a machine too slow for the whole
    /// aperture: the cheapest choice whose estimate errs (p99) within
    /// 0.01 mm of the whole aperture's on the same frames (the
    /// tracking-volume table of docs/BENCHMARKS.md).
    pub const BUDGET: ReceiveAperture = ReceiveAperture::Block { columns: 16, rows: 16 };

    /// The accepted spellings, for messages.
    pub const EXPECTED: &'static str = "\"auto\", \"all\", \"block:CxR\", \"sparse:N\" (N >= 2) or \"sub-aperture:K\"";

    /// Reads `beamform.aperture`'s value; the error says what is expected.
    pub fn parse(text: &str) -> Result<ReceiveAperture, String> {
        let expected = || Self::EXPECTED.to_string();
        let number = |v: &str| v.trim().parse::<u32>().map_err(|_| expected());
        match text.trim().split_once(':') {
            None if text.trim() == "all" => Ok(ReceiveAperture::All),
            None if text.trim() == "auto" => Ok(ReceiveAperture::Auto),
            Some(("sparse", n)) => match number(n)? {
                step @ 2.. => Ok(ReceiveAperture::Sparse { step }),
                _ => Err("\"sparse:N\" with N at least 2, every Nth element (\"all\" is every element)".into()),
            },
            Some(("sub-aperture", k)) => Ok(ReceiveAperture::SubAperture(number(k)?)),
            Some(("block", cr)) => {
                let (c, r) = cr.split_once('x').ok_or_else(expected)?;
                match (number(c)?, number(r)?) {
                    (columns @ 1.., rows @ 1..) => Ok(ReceiveAperture::Block { columns, rows }),
                    _ => Err("\"block:CxR\" with at least one element each way".into()),
                }
            }
            _ => Err(expected()),
        }
    }
}

impl std::fmt::Display for ReceiveAperture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReceiveAperture::All => write!(f, "all"),
            ReceiveAperture::Auto => write!(f, "auto"),
            ReceiveAperture::Sparse { step } => write!(f, "sparse:{step}"),
            ReceiveAperture::SubAperture(k) => write!(f, "sub-aperture:{k}"),
            ReceiveAperture::Block { columns, rows } => write!(f, "block:{columns}x{rows}"),
        }
    }
}

impl Default for Beamform {
    fn default() -> Self {
        Beamform {
            voxel_mm: 0.4,
            tracking_size_mm: 7.2,
            locate_size_mm: [20.0, 20.0, 45.0],
            locate_min_depth_mm: 3.0,
            envelope_fwhm_mm: 0.4,
            f_number_lateral: 1.0,
            f_number_elevational: 1.0,
            threads: 2,
            lattice: true,
            kernel: "auto".into(),
            name: "das".into(),
            contrast: "bmode".into(),
            idle_workers: false,
            beamformer: "das".into(),
            interpolation: "linear".into(),
            aperture: "auto".into(),
        }
    }
}

/// `[register]`: the 3-DoF translation estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Register {
    /// Estimates below this confidence (normalised cross-correlation of the
    /// aligned volumes) are published as low-confidence. Default 0.5.
    pub min_confidence: f64,
    /// Gauss-Newton iterations at most. Default 30.
    pub max_iterations: u32,
    /// Convergence: stop when an update is below this, in voxels. Default 0.002.
    pub tolerance_voxels: f64,
}

impl Default for Register {
    fn default() -> Self {
        Register { min_confidence: 0.5, max_iterations: 30, tolerance_voxels: 0.002 }
    }
}

/// `[tracking]`: whether and how the arm follows the target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Tracking {
    /// Move the arm. With `false` everything runs and is recorded, but the
    /// arm holds. Default true.
    pub enabled: bool,
    /// Share of the measured displacement commanded each round. Default 1.0.
    pub gain: f64,
    /// The robot stage acts only on estimates at or above this confidence.
    /// Default 0.5.
    pub min_confidence: f64,
    /// Largest change of target between two commands, mm: larger jumps are
    /// physically impossible here and are rejected. Default 5.
    pub max_jump_mm: f64,
}

impl Default for Tracking {
    fn default() -> Self {
        Tracking { enabled: true, gain: 1.0, min_confidence: 0.5, max_jump_mm: 5.0 }
    }
}

/// `[robot]`: the arm and its controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Robot {
    /// Controller address. Port 0 (the default "127.0.0.1:0"): the simulated
    /// controller picks a free loopback port and writes it to
    /// `robot-sim.addr` in the run folder.
    pub address: String,
    /// Probe position at the start, world frame, mm. Default [0, 0, 0].
    pub start_position_mm: [f64; 3],
    /// Tool rotation held during the run, degrees. Default [180, 0, 0].
    pub start_rotation_deg: [f64; 3],
    /// Cartesian speed limit of the controller, mm/s. Default 50.
    pub max_speed_mm_s: f64,
    /// Cartesian acceleration limit of the controller, mm/s^2. Default 250.
    pub max_accel_mm_s2: f64,
    /// Internal servo tick of the simulated controller, Hz. Default 1000.
    pub servo_rate_hz: f64,
    /// Seconds the robot stage waits for the controller. Default 10.
    pub connect_timeout_s: f64,
    /// Controller watchdog while tracking: no new target for this long and
    /// the arm makes a controlled stop. The robot stage re-sends its target
    /// at least every third of it. Default 500.
    pub watchdog_ms: f64,
    /// Where the arm is sent: "kalman" (a constant-velocity Kalman filter on
    /// the target's measured world position, extrapolated to when the
    /// command takes effect), "alpha-beta" (the same with fixed gains), or
    /// "none" (where the target was when its frame was acquired: the
    /// paper's law). Default "kalman".
    pub predictor: String,
    /// Kalman: RMS acceleration of the target, mm/s^2: breathing-class
    /// motion (10 mm over 4 s peaks at 25 mm/s^2). Default 20.
    pub predictor_accel_noise_mm_s2: f64,
    /// Kalman: RMS error of one measured position, mm (the band-limited
    /// tracking volume registers to about 0.005 mm). Default 0.01.
    pub predictor_measurement_noise_mm: f64,
    /// Between estimates, send the predicted target this often, ms, so the
    /// arm follows a continuously moving target instead of jumping to a new
    /// point each frame and waiting there (not with predictor "none"). 0:
    /// only on estimates. Default 5.
    pub stream_interval_ms: f64,
    /// Simulated controller: time for a motion command to take effect (and
    /// be answered), ms. Default 2.
    pub command_latency_ms: f64,
    /// Simulated controller: extra, uniformly random, on top of the
    /// latency, ms. Default 1.
    pub command_jitter_ms: f64,
    /// The arm's braking on an emergency stop (category 1: brakes and
    /// motors at their hardware limit, far harder than any planned motion),
    /// mm/s^2. From 50 mm/s, 2500 stops in 20 ms. Default 2500.
    pub estop_decel_mm_s2: f64,
    /// Let the simulated controller listen on an address other than
    /// loopback (anyone on that network could then drive the arm). Default
    /// false.
    pub allow_remote_bind: bool,
    /// The arm's reach: the box around its start pose that the controller
    /// accepts as a safe space, half-extents in mm. Default [200, 200, 100].
    pub reach_half_mm: [f64; 3],
}

impl Default for Robot {
    fn default() -> Self {
        Robot {
            address: "127.0.0.1:0".into(),
            start_position_mm: [0.0, 0.0, 0.0],
            start_rotation_deg: [180.0, 0.0, 0.0],
            max_speed_mm_s: 50.0,
            max_accel_mm_s2: 250.0,
            servo_rate_hz: 1000.0,
            connect_timeout_s: 10.0,
            watchdog_ms: 500.0,
            predictor: "kalman".into(),
            predictor_accel_noise_mm_s2: 20.0,
            predictor_measurement_noise_mm: 0.01,
            stream_interval_ms: 5.0,
            command_latency_ms: 2.0,
            command_jitter_ms: 1.0,
            estop_decel_mm_s2: 2500.0,
            allow_remote_bind: false,
            reach_half_mm: [200.0, 200.0, 100.0],
        }
    }
}

/// `[safety]`: the four levels, owned by the supervisor. A pipeline file
/// must have this section (the supervisor refuses one without it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Safety {
    /// Level 1 (and 2): half-extent of the safe workspace around the arm's
    /// pose at the start of the acquisition: lateral, elevational, depth, mm.
    /// A command outside is never sent, and the controller refuses it too.
    /// Must lie within `robot.reach_half_mm`. Default [50, 50, 5].
    pub workspace_half_mm: [f64; 3],
    /// Level 2: the speed limit loaded into the controller at start, mm/s;
    /// at most the arm's own `robot.max_speed_mm_s`. Default 50.
    pub max_speed_mm_s: f64,
    /// Level 2: the acceleration limit loaded into the controller, mm/s^2;
    /// at most `robot.max_accel_mm_s2`. Default 250.
    pub max_accel_mm_s2: f64,
    /// The supervisor watches the arm's telemetry and the stages and triggers
    /// levels 3 and 4. Switching this off needs `allow_unmonitored = true`
    /// as well, and is logged as an event. Default true.
    pub monitor: bool,
    /// The explicit override that `monitor = false` needs. Default false.
    pub allow_unmonitored: bool,
    /// Level 3 to 4: after an e-stop, the arm must be at rest within this,
    /// ms; else its power is cut. Default 60 (a stop from full speed takes
    /// 20 ms at `robot.estop_decel_mm_s2`).
    pub estop_rest_within_ms: f64,
    /// Telemetry older than this while the arm is powered is a dead link to
    /// the controller: e-stop (its own channel), then power cut. Default 50.
    pub telemetry_timeout_ms: f64,
    /// This many level-1 refusals in a row and the robot stage is killed
    /// (it keeps asking for targets outside the workspace). Default 10.
    pub max_refusals_in_a_row: u32,
    /// Slack on the telemetry checks (workspace faces, speed limit) for the
    /// servo's one-tick steps, mm and mm/s. Default 0.05.
    pub telemetry_slack: f64,
}

impl Default for Safety {
    fn default() -> Self {
        Safety {
            workspace_half_mm: [50.0, 50.0, 5.0],
            max_speed_mm_s: 50.0,
            max_accel_mm_s2: 250.0,
            monitor: true,
            allow_unmonitored: false,
            estop_rest_within_ms: 60.0,
            telemetry_timeout_ms: 50.0,
            max_refusals_in_a_row: 10,
            telemetry_slack: 0.05,
        }
    }
}

/// What the supervisor does when a stage ends by itself (dora-rs's words).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// The run ends (every stage stopped, records kept).
    Never,
    /// Restarted when it fails (a non-zero exit or a signal); a clean exit
    /// ends it for the run.
    OnFailure,
    /// Restarted whenever it ends.
    Always,
}

/// What the arm does while a stage is missing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WhileMissing {
    /// Keep the last target: the robot stage holds (for beamform and
    /// register); for the robot stage itself the controller's watchdog
    /// brings the arm to a controlled stop.
    Hold,
    /// A controlled stop, through the supervisor's own channel to the
    /// controller; tracking resumes when the stage is back.
    Stop,
}

/// One stage process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageSpec {
    /// Executable: a bare name is looked up beside the supervisor's own
    /// executable, then on PATH; a path is used as given.
    pub exec: String,
    /// Extra arguments, after the ones the supervisor passes
    /// (`--run-dir DIR`). Default none.
    #[serde(default)]
    pub args: Vec<String>,
    /// Scheduling niceness of the process (-20 to 19). Default: the
    /// pipeline's priorities (docs/ARCHITECTURE.md): -10 for the scanner
    /// (`acquire`) and the arm's controller (`robot-sim`), which stand for
    /// hardware that keeps its own time; -5 for the loop (`beamform`,
    /// `register`, `robot`), ahead of anything else on the machine. Without
    /// the right to lower niceness (root, or RLIMIT_NICE) every stage is
    /// shifted up by the same amount, so the order among them holds, and
    /// the run says so.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nice: Option<i32>,
    /// Run the whole process under SCHED_IDLE: only on CPU time no other
    /// process wants, its heartbeat too (so a busy machine can make it look
    /// hung). Default false; `beamform.idle_workers` idles only the
    /// beamformer's compute threads.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub idle: Option<bool>,
    /// Real-time priority (SCHED_FIFO, 1 to 99) of the process's threads;
    /// 0 runs it under the normal scheduler at its niceness. Default: 20
    /// for the arm's controller (`robot-sim`), 10 for the scanner
    /// (`acquire`), 0 for the rest: the devices that keep their own time
    /// come before the loop outright, not by a share (by niceness alone the
    /// loop took a quarter of the scanner's core while the AM synthesis ran,
    /// and the scanner fell behind). Their helper threads (the recording's
    /// writer, CSV writers, heartbeats) leave it. Where the user may not
    /// (not root, no RLIMIT_RTPRIO) they run at their niceness, and the run
    /// says so.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub realtime: Option<u32>,
    /// "never", "on-failure" or "always". Default "on-failure" for
    /// beamform, register and robot; "never" for acquire (a new scanner
    /// process would restart the sequence) and robot-sim (the arm's
    /// controller: its loss is a power cut, and a person brings it back).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restart: Option<Restart>,
    /// At most this many restarts within `restart_window_s`; one more and
    /// the stage stays down (for beamform, register, robot the acquisition
    /// goes on; for the others the run ends). Default 5.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// Default 60.
    #[serde(default = "default_restart_window_s")]
    pub restart_window_s: f64,
    /// Wait before a restart, doubled for each restart in the window, ms.
    /// Default 50.
    #[serde(default = "default_restart_backoff_ms")]
    pub restart_backoff_ms: f64,
    /// What the arm does while this stage is missing: "hold" or "stop".
    /// Default "hold".
    #[serde(default = "default_while_missing")]
    pub while_missing: WhileMissing,
}

fn default_max_restarts() -> u32 {
    5
}
fn default_restart_window_s() -> f64 {
    60.0
}
fn default_restart_backoff_ms() -> f64 {
    50.0
}
fn default_while_missing() -> WhileMissing {
    WhileMissing::Hold
}

impl StageSpec {
    fn named(exec: &str) -> StageSpec {
        StageSpec {
            exec: exec.into(),
            args: Vec::new(),
            nice: None,
            idle: None,
            realtime: None,
            restart: None,
            max_restarts: default_max_restarts(),
            restart_window_s: default_restart_window_s(),
            restart_backoff_ms: default_restart_backoff_ms(),
            while_missing: default_while_missing(),
        }
    }

    /// The restart policy of stage `id`.
    pub fn restart_for(&self, id: &str) -> Restart {
        self.restart.unwrap_or(if matches!(id, "acquire" | "robot-sim") { Restart::Never } else { Restart::OnFailure })
    }

    /// The niceness to run stage `id` at.
    pub fn nice_for(&self, id: &str) -> i32 {
        self.nice.unwrap_or(match id {
            "acquire" | "robot-sim" => -10,
            _ => -5,
        })
    }

    /// The real-time (SCHED_FIFO) priority to run stage `id` at; 0: none.
    pub fn realtime_for(&self, id: &str) -> u32 {
        self.realtime.unwrap_or(match id {
            "robot-sim" => 20,
            "acquire" => 10,
            _ => 0,
        })
    }

    /// Whether the stage runs under SCHED_IDLE.
    pub fn idle_for(&self) -> bool {
        self.idle.unwrap_or(false)
    }
}

/// `[stages.<id>]`: the processes of the pipeline. The ids are fixed; an
/// unknown id is refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Stages {
    pub acquire: StageSpec,
    pub beamform: StageSpec,
    pub register: StageSpec,
    pub robot: StageSpec,
    #[serde(rename = "robot-sim")]
    pub robot_sim: StageSpec,
}

impl Default for Stages {
    fn default() -> Self {
        Stages {
            acquire: StageSpec::named("acquire"),
            beamform: StageSpec::named("beamform"),
            register: StageSpec::named("register"),
            robot: StageSpec::named("robot"),
            robot_sim: StageSpec::named("robot-sim"),
        }
    }
}

/// The stage ids, in start order (the controller first, the scanner last).
pub const STAGE_IDS: [&str; 5] = ["robot-sim", "robot", "register", "beamform", "acquire"];

impl Stages {
    pub fn get(&self, id: &str) -> Option<&StageSpec> {
        match id {
            "acquire" => Some(&self.acquire),
            "beamform" => Some(&self.beamform),
            "register" => Some(&self.register),
            "robot" => Some(&self.robot),
            "robot-sim" => Some(&self.robot_sim),
            _ => None,
        }
    }
}

/// One value that breaks a rule.
#[derive(Debug, Clone, PartialEq)]
pub struct Invalid {
    /// Dotted key, e.g. `motion.speed_mm_s`.
    pub key: String,
    /// What is expected, e.g. `a speed in (0, 30] mm/s`.
    pub expected: String,
    /// What was found.
    pub found: String,
}

impl std::fmt::Display for Invalid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} = {}: expected {}", self.key, self.found, self.expected)
    }
}

struct Checker(Vec<Invalid>);

impl Checker {
    fn range(&mut self, key: &str, v: f64, lo: f64, hi: f64, lo_open: bool, what: &str) {
        let ok = v.is_finite() && (if lo_open { v > lo } else { v >= lo }) && v <= hi;
        if !ok {
            let open = if lo_open { "(" } else { "[" };
            self.0.push(Invalid { key: key.into(), expected: format!("{what} in {open}{lo}, {hi}]"), found: v.to_string() });
        }
    }

    fn fail(&mut self, key: &str, expected: impl Into<String>, found: impl std::fmt::Display) {
        self.0.push(Invalid { key: key.into(), expected: expected.into(), found: found.to_string() });
    }
}

impl Pipeline {
    /// Reads a resolved pipeline file (as the supervisor wrote it).
    pub fn from_toml(text: &str) -> Result<Pipeline, toml::de::Error> {
        toml::from_str(text)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("pipeline serialises")
    }

    /// Wall-clock seconds the acquisition takes.
    pub fn wall_duration_s(&self) -> f64 {
        self.run.duration_s * self.run.time_scale
    }

    /// Frames the run acquires.
    pub fn frames(&self) -> u64 {
        (self.run.duration_s * self.sequence.volume_rate_hz).round() as u64
    }

    /// Checks every value against its rule; returns every broken rule.
    pub fn validate(&self) -> Result<(), Vec<Invalid>> {
        let mut c = Checker(Vec::new());
        let r = &self.run;
        c.range("run.duration_s", r.duration_s, 0.0, 3600.0, true, "seconds");
        c.range("run.time_scale", r.time_scale, 1.0, 100.0, false, "a slow-down of the world, 1 for real time");
        c.range("run.startup_timeout_s", r.startup_timeout_s, 0.0, 600.0, true, "seconds");
        c.range("run.stop_timeout_s", r.stop_timeout_s, 0.0, 60.0, true, "seconds");
        c.range("run.heartbeat_ms", r.heartbeat_ms, 1.0, 1000.0, false, "milliseconds");
        c.range("run.stall_timeout_ms", r.stall_timeout_ms, 100.0, 600000.0, false, "milliseconds");
        c.range("run.starved_timeout_ms", r.starved_timeout_ms, 0.0, 600000.0, false, "milliseconds");
        if r.hang_timeout_ms < 3.0 * r.heartbeat_ms {
            c.fail("run.hang_timeout_ms", format!("at least three heartbeats, {} ms", 3.0 * r.heartbeat_ms), r.hang_timeout_ms);
        }
        if r.out_dir.trim().is_empty() {
            c.fail("run.out_dir", "a folder name", "\"\"");
        }
        if r.name.is_empty() || !r.name.chars().all(|ch| ch.is_ascii_alphanumeric() || "-_.".contains(ch)) {
            c.fail("run.name", "letters, digits, '-', '_' or '.'", format!("{:?}", r.name));
        }
        if !r.iox_prefix.chars().all(|ch| ch.is_ascii_alphanumeric() || "-_.".contains(ch)) {
            c.fail("run.iox_prefix", "letters, digits, '-', '_' or '.' (or empty)", format!("{:?}", r.iox_prefix));
        }

        let p = &self.probe;
        if !["vermon-1024", "matrix"].contains(&p.preset.as_str()) {
            c.fail("probe.preset", "\"vermon-1024\" or \"matrix\" (or a probe.file)", format!("{:?}", p.preset));
        }
        c.range("probe.columns", p.columns as f64, 1.0, 256.0, false, "a count");
        c.range("probe.rows", p.rows as f64, 1.0, 256.0, false, "a count");
        c.range("probe.pitch_mm", p.pitch_mm, 0.0, 5.0, true, "a pitch in mm");
        c.range("probe.fill_factor", p.fill_factor, 0.0, 1.0, true, "a share");
        c.range("probe.centre_frequency_mhz", p.centre_frequency_mhz, 0.5, 50.0, false, "a frequency in MHz");
        c.range("probe.fractional_bandwidth", p.fractional_bandwidth, 0.1, 1.5, false, "a fractional bandwidth");

        let s = &self.sequence;
        if !["am", "bmode"].contains(&s.kind.as_str()) {
            c.fail("sequence.kind", "\"am\" (amplitude modulation) or \"bmode\" (full aperture only)", format!("{:?}", s.kind));
        }
        c.range("sequence.receive_start_mm", s.receive_start_mm, 0.0, s.depth_mm - 1.0, false, "a depth in mm, at least 1 mm above sequence.depth_mm");
        c.range("sequence.pulse_interval_round_trips", s.pulse_interval_round_trips, 1.0, 100.0, false, "a multiple of the round trip");
        c.range(
            "sequence.pulse_interval_depth_mm",
            s.pulse_interval_depth_mm,
            s.depth_mm.min(200.0),
            1000.0,
            false,
            "a depth in mm, at least sequence.depth_mm (echoes must return before the next pulse)",
        );
        c.range("sequence.volume_rate_hz", s.volume_rate_hz, 0.0, 2000.0, true, "a rate in Hz");
        c.range("sequence.depth_mm", s.depth_mm, 5.0, 200.0, false, "a depth in mm");
        c.range("sequence.sampling_factor", s.sampling_factor, 2.5, 16.0, false, "a multiple of the centre frequency");
        c.range("sequence.speed_of_sound_m_s", s.speed_of_sound_m_s, 1000.0, 2000.0, false, "a speed in m/s");
        let sc = &self.scanner;
        c.range("scanner.channels", sc.channels as f64, 1.0, 4096.0, false, "a channel count");
        if s.volume_rate_hz.is_finite() && s.volume_rate_hz > 0.0 && sc.channels > 0 {
            // Every event of one volume must fire before the next volume
            // starts (elements / channels sub-apertures; the preset's 1024).
            let sub_apertures = 1024u32.div_ceil(sc.channels).max(1);
            let volume_s = s.events_per_volume(sub_apertures) as f64 * s.pulse_interval_s();
            if volume_s * s.volume_rate_hz > 1.0 {
                c.fail(
                    "sequence.volume_rate_hz",
                    format!(
                        "at most {:.0} Hz: {} events of {:.0} us each take {:.2} ms",
                        1.0 / volume_s,
                        s.events_per_volume(sub_apertures),
                        s.pulse_interval_s() * 1e6,
                        volume_s * 1e3
                    ),
                    s.volume_rate_hz,
                );
            }
        }

        c.range("scanner.channel_noise_db", sc.channel_noise_db, -120.0, 20.0, false, "a level in dB");
        c.range("scanner.peak_fraction_of_full_scale", sc.peak_fraction_of_full_scale, 0.0, 1.0, true, "a share");
        c.range("scanner.transfer_ms", sc.transfer_ms, 0.0, 100.0, false, "milliseconds");
        c.range("scanner.buffer_frames", sc.buffer_frames as f64, 1.0, 1000.0, false, "a count of frames");

        let ph = &self.phantom;
        c.range("phantom.landmark_diameter_mm", ph.landmark_diameter_mm, 0.05, 10.0, false, "a diameter in mm");
        c.range("phantom.landmark_scatterers", ph.landmark_scatterers as f64, 1.0, 20000.0, false, "a count");
        c.range("phantom.speckle_per_mm3", ph.speckle_per_mm3, 0.0, 50.0, false, "a density per mm^3");
        c.range("phantom.speckle_amplitude", ph.speckle_amplitude, 0.0, 10.0, false, "a relative amplitude");
        c.range("phantom.attenuation_db_mhz_cm", ph.attenuation_db_mhz_cm, 0.0, 10.0, false, "dB/(MHz cm)");
        if !["crossed-channels", "landmark"].contains(&ph.preset.as_str()) {
            c.fail("phantom.preset", "\"crossed-channels\" or \"landmark\" (or a phantom.file)", format!("{:?}", ph.preset));
        }
        if ph.file.is_empty() {
            ph.check_geometry(&mut |key, expected, found| c.fail(&format!("phantom.{key}"), expected, found));
        }
        let [lx, ly, lz] = ph.landmark_position_mm;
        if !(lx.is_finite() && ly.is_finite() && lz > 2.0 && lz < s.depth_mm - 2.0) {
            c.fail(
                "phantom.landmark_position_mm",
                format!("a point with depth between 2 mm and {} mm", s.depth_mm - 2.0),
                format!("{:?}", ph.landmark_position_mm),
            );
        }

        let m = &self.motion;
        if !["constant", "steps", "mix", "sine", "csv", "none"].contains(&m.profile.as_str()) {
            c.fail("motion.profile", "\"constant\", \"steps\", \"mix\", \"sine\", \"csv\" or \"none\"", format!("{:?}", m.profile));
        }
        if m.profile == "csv" && m.csv.is_empty() {
            c.fail("motion.csv", "a trace file (columns t_s, x_mm, y_mm, z_mm) for the \"csv\" profile", "\"\"");
        }
        if m.profile == "sine" {
            c.range("motion.amplitude_mm", m.amplitude_mm, 0.0, 100.0, true, "an amplitude in mm");
            c.range("motion.period_s", m.period_s, 0.1, 600.0, false, "a period in s");
            let omega = 2.0 * std::f64::consts::PI / m.period_s;
            if m.amplitude_mm * omega > m.max_speed_mm_s {
                c.fail(
                    "motion.amplitude_mm",
                    format!(
                        "a sine whose peak speed (amplitude x 2 pi / period = {:.1} mm/s) is within motion.max_speed_mm_s = {}",
                        m.amplitude_mm * omega,
                        m.max_speed_mm_s
                    ),
                    m.amplitude_mm,
                );
            }
            if m.amplitude_mm * omega * omega > m.max_accel_mm_s2 {
                c.fail(
                    "motion.period_s",
                    format!(
                        "a sine whose peak acceleration ({:.1} mm/s^2) is within motion.max_accel_mm_s2 = {}",
                        m.amplitude_mm * omega * omega,
                        m.max_accel_mm_s2
                    ),
                    m.period_s,
                );
            }
        }
        if m.direction.unit().is_none() {
            c.fail("motion.direction", "\"lateral\", \"elevational\", \"axial\", \"arbitrary\" or a non-zero vector [x, y, z]", format!("{:?}", m.direction));
        }
        c.range("motion.max_speed_mm_s", m.max_speed_mm_s, 0.0, 500.0, true, "a speed in mm/s");
        c.range("motion.max_accel_mm_s2", m.max_accel_mm_s2, 0.0, 5000.0, true, "an acceleration in mm/s^2");
        c.range("motion.speed_mm_s", m.speed_mm_s, 0.0, m.max_speed_mm_s, true, "a speed (the stage's limit is motion.max_speed_mm_s) in mm/s");
        c.range("motion.accel_mm_s2", m.accel_mm_s2, 0.0, m.max_accel_mm_s2, true, "an acceleration (limit motion.max_accel_mm_s2) in mm/s^2");
        c.range("motion.range_mm", m.range_mm, 0.0, 200.0, true, "a travel in mm");
        c.range("motion.start_delay_s", m.start_delay_s, 0.0, 3600.0, false, "seconds");
        c.range("motion.round_trips", m.round_trips as f64, 1.0, 1000.0, false, "a count");
        if m.profile == "steps" && m.max_speed_mm_s < 5.0 {
            c.fail("motion.max_speed_mm_s", "at least 5 mm/s for the \"steps\" profile", m.max_speed_mm_s);
        }

        let b = &self.beamform;
        c.range("beamform.voxel_mm", b.voxel_mm, 0.02, 2.0, false, "a voxel size in mm");
        c.range("beamform.tracking_size_mm", b.tracking_size_mm, 2.0, 40.0, false, "an edge in mm");
        for (i, v) in b.locate_size_mm.iter().enumerate() {
            c.range(&format!("beamform.locate_size_mm[{i}]"), *v, 1.0, 200.0, false, "an extent in mm");
        }
        c.range("beamform.locate_min_depth_mm", b.locate_min_depth_mm, 0.0, s.depth_mm, false, "a depth in mm");
        c.range("beamform.envelope_fwhm_mm", b.envelope_fwhm_mm, 0.0, 5.0, false, "a length in mm (0: the full band)");
        c.range("beamform.f_number_lateral", b.f_number_lateral, 0.1, 10.0, false, "an f-number");
        c.range("beamform.f_number_elevational", b.f_number_elevational, 0.1, 10.0, false, "an f-number");
        c.range("beamform.threads", b.threads as f64, 0.0, 256.0, false, "a thread count");
        if !["auto", "lattice", "avx2", "portable"].contains(&b.kernel.as_str()) {
            c.fail("beamform.kernel", "\"auto\", \"lattice\", \"avx2\" or \"portable\"", format!("{:?}", b.kernel));
        }
        if !["das", "cov"].contains(&b.beamformer.as_str()) {
            c.fail("beamform.beamformer", "\"das\" or \"cov\"", format!("{:?}", b.beamformer));
        }
        if !["linear", "sinc"].contains(&b.interpolation.as_str()) {
            c.fail("beamform.interpolation", "\"linear\" or \"sinc\"", format!("{:?}", b.interpolation));
        }
        if let Err(expected) = ReceiveAperture::parse(&b.aperture) {
            c.fail("beamform.aperture", expected, format!("{:?}", b.aperture));
        }
        if !["bmode", "am"].contains(&b.contrast.as_str()) {
            c.fail("beamform.contrast", "\"bmode\" or \"am\"", format!("{:?}", b.contrast));
        } else if b.contrast == "am" && s.kind != "am" {
            c.fail("beamform.contrast", "\"bmode\": contrast volumes need sequence.kind = \"am\"", format!("{:?}", b.contrast));
        }
        if b.name.is_empty() || b.name.len() > 32 {
            c.fail("beamform.name", "a name of 1 to 32 bytes", format!("{:?}", b.name));
        }

        let g = &self.register;
        c.range("register.min_confidence", g.min_confidence, -1.0, 1.0, false, "a correlation");
        c.range("register.max_iterations", g.max_iterations as f64, 1.0, 1000.0, false, "a count");
        c.range("register.tolerance_voxels", g.tolerance_voxels, 0.0, 1.0, true, "a step in voxels");

        let t = &self.tracking;
        c.range("tracking.gain", t.gain, 0.0, 1.5, true, "a gain");
        c.range("tracking.min_confidence", t.min_confidence, -1.0, 1.0, false, "a correlation");
        c.range("tracking.max_jump_mm", t.max_jump_mm, 0.0, 100.0, true, "a distance in mm");

        let rb = &self.robot;
        if rb.address.parse::<std::net::SocketAddr>().is_err() {
            c.fail("robot.address", "an address like \"127.0.0.1:10003\" (port 0: let the simulator pick)", format!("{:?}", rb.address));
        }
        c.range("robot.max_speed_mm_s", rb.max_speed_mm_s, 0.0, 1000.0, true, "a speed in mm/s");
        c.range("robot.max_accel_mm_s2", rb.max_accel_mm_s2, 0.0, 10000.0, true, "an acceleration in mm/s^2");
        c.range("robot.servo_rate_hz", rb.servo_rate_hz, 100.0, 10000.0, false, "a rate in Hz");
        c.range("robot.connect_timeout_s", rb.connect_timeout_s, 0.0, 120.0, true, "seconds");
        c.range("robot.watchdog_ms", rb.watchdog_ms, 20.0, 10000.0, false, "milliseconds");
        if !["kalman", "alpha-beta", "none"].contains(&rb.predictor.as_str()) {
            c.fail("robot.predictor", "\"kalman\", \"alpha-beta\" or \"none\"", format!("{:?}", rb.predictor));
        }
        c.range("robot.predictor_accel_noise_mm_s2", rb.predictor_accel_noise_mm_s2, 0.0, 10000.0, true, "an acceleration in mm/s^2");
        c.range("robot.predictor_measurement_noise_mm", rb.predictor_measurement_noise_mm, 0.0, 10.0, true, "a distance in mm");
        c.range("robot.command_latency_ms", rb.command_latency_ms, 0.0, 1000.0, false, "milliseconds");
        if rb.stream_interval_ms != 0.0 {
            c.range("robot.stream_interval_ms", rb.stream_interval_ms, 1.0, 1000.0, false, "milliseconds (or 0: off)");
        }
        c.range("robot.command_jitter_ms", rb.command_jitter_ms, 0.0, 1000.0, false, "milliseconds");
        // A motion the arm cannot follow is refused before anything moves.
        let (peak_speed, peak_accel) = match m.profile.as_str() {
            "constant" => (m.speed_mm_s, m.accel_mm_s2),
            "steps" => (5.0, m.accel_mm_s2),
            "mix" => (4.0, m.accel_mm_s2),
            "sine" => {
                let w = 2.0 * std::f64::consts::PI / m.period_s;
                (m.amplitude_mm * w, m.amplitude_mm * w * w)
            }
            _ => (0.0, 0.0),
        };
        if peak_speed >= rb.max_speed_mm_s {
            c.fail("robot.max_speed_mm_s", format!("more than the motion's peak speed, {peak_speed:.1} mm/s: the arm could not follow it"), rb.max_speed_mm_s);
        }
        if peak_accel >= rb.max_accel_mm_s2 {
            c.fail(
                "robot.max_accel_mm_s2",
                format!("more than the motion's peak acceleration, {peak_accel:.1} mm/s^2: the arm could not follow it"),
                rb.max_accel_mm_s2,
            );
        }
        if !rb.start_position_mm.iter().chain(&rb.start_rotation_deg).all(|v| v.is_finite()) {
            c.fail("robot.start_position_mm", "finite numbers", format!("{:?}", rb.start_position_mm));
        }

        c.range("record.max_gb", self.record.max_gb, 0.0, 1e6, false, "GB (0: no cap)");
        c.range("replay.rate_hz", self.replay.rate_hz, 0.0, 2000.0, false, "a rate in Hz (0: the recorded rate)");

        let sf = &self.safety;
        for (i, v) in sf.workspace_half_mm.iter().enumerate() {
            c.range(
                &format!("safety.workspace_half_mm[{i}]"),
                *v,
                0.0,
                rb.reach_half_mm[i],
                true,
                "a half-extent in mm within the arm's reach (robot.reach_half_mm)",
            );
            c.range(&format!("robot.reach_half_mm[{i}]"), rb.reach_half_mm[i], 0.0, 2000.0, true, "a half-extent in mm");
        }
        c.range("safety.max_speed_mm_s", sf.max_speed_mm_s, 0.0, rb.max_speed_mm_s, true, "a speed in mm/s at most the arm's own limit (robot.max_speed_mm_s)");
        c.range(
            "safety.max_accel_mm_s2",
            sf.max_accel_mm_s2,
            0.0,
            rb.max_accel_mm_s2,
            true,
            "an acceleration in mm/s^2 at most the arm's own limit (robot.max_accel_mm_s2)",
        );
        c.range(
            "robot.estop_decel_mm_s2",
            rb.estop_decel_mm_s2,
            rb.max_accel_mm_s2,
            100000.0,
            false,
            "a deceleration in mm/s^2, at least robot.max_accel_mm_s2",
        );
        if !sf.monitor && !sf.allow_unmonitored {
            c.fail(
                "safety.monitor",
                "true, or false together with safety.allow_unmonitored = true (the arm then runs without the supervisor's levels 3 and 4)",
                false,
            );
        }
        c.range("safety.estop_rest_within_ms", sf.estop_rest_within_ms, 1.0, 5000.0, false, "milliseconds");
        // The bound must leave time for the stop itself.
        let stop_ms = 1e3 * sf.max_speed_mm_s / rb.estop_decel_mm_s2;
        if sf.estop_rest_within_ms < stop_ms {
            c.fail(
                "safety.estop_rest_within_ms",
                format!("at least the {stop_ms:.0} ms an e-stop from safety.max_speed_mm_s takes at robot.estop_decel_mm_s2"),
                sf.estop_rest_within_ms,
            );
        }
        c.range("safety.telemetry_timeout_ms", sf.telemetry_timeout_ms, 5.0, 5000.0, false, "milliseconds");
        c.range("safety.max_refusals_in_a_row", sf.max_refusals_in_a_row as f64, 1.0, 1e6, false, "a count");
        c.range("safety.telemetry_slack", sf.telemetry_slack, 0.0, 10.0, false, "mm (and mm/s)");

        for id in STAGE_IDS {
            if let Some(s) = self.stages.get(id) {
                if s.exec.trim().is_empty() {
                    c.fail(&format!("stages.{id}.exec"), "an executable name or path", "\"\"");
                }
                if let Some(n) = s.nice {
                    c.range(&format!("stages.{id}.nice"), n as f64, -20.0, 19.0, false, "a niceness");
                }
                if let Some(p) = s.realtime {
                    c.range(&format!("stages.{id}.realtime"), p as f64, 0.0, 99.0, false, "a SCHED_FIFO priority (0: none)");
                }
                c.range(&format!("stages.{id}.max_restarts"), s.max_restarts as f64, 0.0, 1000.0, false, "a count");
                c.range(&format!("stages.{id}.restart_window_s"), s.restart_window_s, 0.0, 86400.0, true, "seconds");
                c.range(&format!("stages.{id}.restart_backoff_ms"), s.restart_backoff_ms, 0.0, 60000.0, false, "milliseconds");
                if id == "acquire" && s.restart_for(id) != Restart::Never {
                    c.fail(
                        "stages.acquire.restart",
                        "\"never\": a new scanner process would start the sequence and the recording again",
                        format!("{:?}", s.restart_for(id)),
                    );
                }
            }
        }

        if c.0.is_empty() { Ok(()) } else { Err(c.0) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip() {
        let p = Pipeline::default();
        p.validate().unwrap();
        let back = Pipeline::from_toml(&p.to_toml()).unwrap();
        assert_eq!(back, p);
        assert_eq!(p.frames(), 1700);
    }

    #[test]
    fn unknown_keys_are_refused_with_their_name() {
        let e = Pipeline::from_toml("[motion]\nspeeed_mm_s = 3\n").unwrap_err();
        assert!(e.to_string().contains("speeed_mm_s"), "{e}");
        let e = Pipeline::from_toml("[stages.beamformer]\nexec = \"x\"\n").unwrap_err();
        assert!(e.to_string().contains("beamformer"), "{e}");
    }

    #[test]
    fn out_of_range_values_name_key_and_rule() {
        let mut p = Pipeline::default();
        p.motion.speed_mm_s = 40.0;
        p.motion.direction = Direction::Named("sideways".into());
        let errs = p.validate().unwrap_err();
        let keys: Vec<_> = errs.iter().map(|e| e.key.as_str()).collect();
        assert_eq!(keys, ["motion.direction", "motion.speed_mm_s"]);
        assert!(errs[1].expected.contains("30"), "{}", errs[1]);
    }

    #[test]
    fn an_inconsistent_or_silently_disabled_safety_section_is_refused() {
        let keys = |p: &Pipeline| p.validate().unwrap_err().iter().map(|e| e.key.clone()).collect::<Vec<_>>();
        let mut p = Pipeline::default();
        p.safety.workspace_half_mm[0] = 250.0;
        assert_eq!(keys(&p), ["safety.workspace_half_mm[0]"], "larger than the arm's reach");
        let mut p = Pipeline::default();
        p.safety.max_speed_mm_s = 80.0;
        p.safety.max_accel_mm_s2 = 300.0;
        assert_eq!(keys(&p), ["safety.max_speed_mm_s", "safety.max_accel_mm_s2"], "above the arm's own limits");
        let mut p = Pipeline::default();
        p.safety.monitor = false;
        assert_eq!(keys(&p), ["safety.monitor"], "disabled without the override");
        p.safety.allow_unmonitored = true;
        p.validate().unwrap();
        let mut p = Pipeline::default();
        p.safety.estop_rest_within_ms = 10.0;
        let errs = p.validate().unwrap_err();
        assert!(errs[0].expected.contains("20 ms an e-stop"), "{}", errs[0]);
        let mut p = Pipeline::default();
        p.stages.acquire.restart = Some(Restart::Always);
        assert_eq!(keys(&p), ["stages.acquire.restart"]);
        assert_eq!(Pipeline::default().stages.beamform.restart_for("beamform"), Restart::OnFailure);
        assert_eq!(Pipeline::default().stages.robot_sim.restart_for("robot-sim"), Restart::Never);
    }

    #[test]
    fn directions_normalise() {
        let d = Direction::Vector([3.0, 4.0, 0.0]).unit().unwrap();
        assert!((d[0] - 0.6).abs() < 1e-12 && (d[1] - 0.8).abs() < 1e-12);
        assert!(Direction::Vector([0.0; 3]).unit().is_none());
        let a = Direction::Named("arbitrary".into()).unit().unwrap();
        assert!((a[0] - a[1]).abs() < 1e-12 && a[2] == 0.0);
    }
}
