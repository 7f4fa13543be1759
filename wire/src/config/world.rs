//! The simulated world: the probe, what it fires (`[sequence]`), the
//! scanner's receive chain, the phantom and the stage that moves it.

use super::Checker;
use serde::{Deserialize, Serialize};

/// `[probe]`: the matrix array.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Probe {
    /// "vermon-1024": the paper's probe, 32 columns x 35 rows at 0.3 mm of
    /// which rows 8, 17 and 26 are blank (1024 active elements in four
    /// blocks of 32 x 8, 9.6 x 10.5 mm). "matrix": a full `columns x rows`
    /// grid at `pitch_mm`. Default "vermon-1024".
    pub preset: ProbePreset,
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
            preset: ProbePreset::Vermon1024,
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

choice! {
    /// The probe a preset builds (`probe.preset`).
    pub enum ProbePreset {
        /// The paper's 1024-element matrix probe.
        Vermon1024 = "vermon-1024",
        /// A full `columns x rows` grid.
        Matrix = "matrix",
    }
}

choice! {
    /// What is fired (`sequence.kind`).
    pub enum SequenceKind {
        /// Amplitude modulation: half A, full, half B per sub-aperture.
        AmplitudeModulation = "am",
        /// The full aperture only.
        BMode = "bmode",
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
    pub kind: SequenceKind,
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
            kind: SequenceKind::AmplitudeModulation,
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
        sub_apertures * if self.kind == SequenceKind::AmplitudeModulation { 3 } else { 1 }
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
    pub preset: PhantomPreset,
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
            preset: PhantomPreset::CrossedChannels,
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

choice! {
    /// The phantom a preset builds (`phantom.preset`).
    pub enum PhantomPreset {
        /// The landmark and the flow channels with their bubbles.
        CrossedChannels = "crossed-channels",
        /// The landmark alone.
        Landmark = "landmark",
    }
}

choice! {
    /// How the stage moves (`motion.profile`).
    pub enum MotionProfile {
        /// Round trips at one cruise speed (`speed_mm_s`).
        Constant = "constant",
        /// The paper's protocol: five round trips at 1 to 5 mm/s.
        Steps = "steps",
        /// Round trips alternating 4 and 2 mm/s.
        Mix = "mix",
        /// Breathing-like (`amplitude_mm`, `period_s`).
        Sine = "sine",
        /// A recorded trace (`csv`).
        Csv = "csv",
        /// The phantom stays still.
        None = "none",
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
    pub profile: MotionProfile,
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
            profile: MotionProfile::Constant,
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

impl Probe {
    pub(super) fn check(&self, c: &mut Checker) {
        let p = self;
        c.range("probe.columns", p.columns as f64, 1.0, 256.0, false, "a count");
        c.range("probe.rows", p.rows as f64, 1.0, 256.0, false, "a count");
        c.range("probe.pitch_mm", p.pitch_mm, 0.0, 5.0, true, "a pitch in mm");
        c.range("probe.fill_factor", p.fill_factor, 0.0, 1.0, true, "a share");
        c.range("probe.centre_frequency_mhz", p.centre_frequency_mhz, 0.5, 50.0, false, "a frequency in MHz");
        c.range("probe.fractional_bandwidth", p.fractional_bandwidth, 0.1, 1.5, false, "a fractional bandwidth");
    }
}

impl Sequence {
    /// Its ranges, and that a volume's events fit in a volume's period
    /// through `scanner`'s channels.
    pub(super) fn check(&self, c: &mut Checker, scanner: &Scanner) {
        let s = self;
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
        if s.volume_rate_hz.is_finite() && s.volume_rate_hz > 0.0 && scanner.channels > 0 {
            // Every event of one volume must fire before the next volume
            // starts (elements / channels sub-apertures; the preset's 1024).
            let sub_apertures = 1024u32.div_ceil(scanner.channels).max(1);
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
    }
}

impl Scanner {
    pub(super) fn check(&self, c: &mut Checker) {
        let sc = self;
        c.range("scanner.channels", sc.channels as f64, 1.0, 4096.0, false, "a channel count");
        c.range("scanner.channel_noise_db", sc.channel_noise_db, -120.0, 20.0, false, "a level in dB");
        c.range("scanner.peak_fraction_of_full_scale", sc.peak_fraction_of_full_scale, 0.0, 1.0, true, "a share");
        c.range("scanner.transfer_ms", sc.transfer_ms, 0.0, 100.0, false, "milliseconds");
        c.range("scanner.buffer_frames", sc.buffer_frames as f64, 1.0, 1000.0, false, "a count of frames");
    }
}

impl Phantom {
    /// Its ranges and geometry, the landmark within `depth_mm`.
    pub(super) fn check(&self, c: &mut Checker, depth_mm: f64) {
        let ph = self;
        c.range("phantom.landmark_diameter_mm", ph.landmark_diameter_mm, 0.05, 10.0, false, "a diameter in mm");
        c.range("phantom.landmark_scatterers", ph.landmark_scatterers as f64, 1.0, 20000.0, false, "a count");
        c.range("phantom.speckle_per_mm3", ph.speckle_per_mm3, 0.0, 50.0, false, "a density per mm^3");
        c.range("phantom.speckle_amplitude", ph.speckle_amplitude, 0.0, 10.0, false, "a relative amplitude");
        c.range("phantom.attenuation_db_mhz_cm", ph.attenuation_db_mhz_cm, 0.0, 10.0, false, "dB/(MHz cm)");
        if ph.file.is_empty() {
            ph.check_geometry(&mut |key, expected, found| c.fail(&format!("phantom.{key}"), expected, found));
        }
        let [lx, ly, lz] = ph.landmark_position_mm;
        if !(lx.is_finite() && ly.is_finite() && lz > 2.0 && lz < depth_mm - 2.0) {
            c.fail(
                "phantom.landmark_position_mm",
                format!("a point with depth between 2 mm and {} mm", depth_mm - 2.0),
                format!("{:?}", ph.landmark_position_mm),
            );
        }
    }
}

impl Motion {
    /// The profile's peak speed, mm/s, and acceleration, mm/s^2, as far as
    /// the pipeline file tells (a recorded trace's are known once it is
    /// read: 0 here).
    pub fn peaks(&self) -> (f64, f64) {
        match self.profile {
            MotionProfile::Constant => (self.speed_mm_s, self.accel_mm_s2),
            MotionProfile::Steps => (5.0, self.accel_mm_s2),
            MotionProfile::Mix => (4.0, self.accel_mm_s2),
            MotionProfile::Sine => {
                let w = 2.0 * std::f64::consts::PI / self.period_s;
                (self.amplitude_mm * w, self.amplitude_mm * w * w)
            }
            MotionProfile::Csv | MotionProfile::None => (0.0, 0.0),
        }
    }

    pub(super) fn check(&self, c: &mut Checker) {
        let m = self;
        if m.profile == MotionProfile::Csv && m.csv.is_empty() {
            c.fail("motion.csv", "a trace file (columns t_s, x_mm, y_mm, z_mm) for the \"csv\" profile", "\"\"");
        }
        if m.profile == MotionProfile::Sine {
            c.range("motion.amplitude_mm", m.amplitude_mm, 0.0, 100.0, true, "an amplitude in mm");
            c.range("motion.period_s", m.period_s, 0.1, 600.0, false, "a period in s");
            let (peak_speed, peak_accel) = m.peaks();
            if peak_speed > m.max_speed_mm_s {
                c.fail(
                    "motion.amplitude_mm",
                    format!(
                        "a sine whose peak speed (amplitude x 2 pi / period = {peak_speed:.1} mm/s) is within motion.max_speed_mm_s = {}",
                        m.max_speed_mm_s
                    ),
                    m.amplitude_mm,
                );
            }
            if peak_accel > m.max_accel_mm_s2 {
                c.fail(
                    "motion.period_s",
                    format!("a sine whose peak acceleration ({peak_accel:.1} mm/s^2) is within motion.max_accel_mm_s2 = {}", m.max_accel_mm_s2),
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
        if m.profile == MotionProfile::Steps && m.max_speed_mm_s < 5.0 {
            c.fail("motion.max_speed_mm_s", "at least 5 mm/s for the \"steps\" profile", m.max_speed_mm_s);
        }
    }
}
