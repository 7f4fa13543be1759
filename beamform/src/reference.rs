//! The slow, obvious delay-and-sum: every voxel, every channel, in f64.
//!
//! No fixed point, no tables, no blocking: the analytic signal at the exact
//! round-trip delay, linearly interpolated, apodised by the same f-number
//! taper. Every channel of every event the volume uses is summed with its
//! sign (B-mode: the full transmits; contrast: full - half A - half B), with
//! no composing of channel data first. The fast kernels are tested against
//! it.

use crate::analytic::AnalyticFir;
use crate::das::{DasParams, taper};
use crate::receive::Contrast;
use wire::Grid;
use wire::sequence::{SequenceDescriptor, TransmitRole};

/// Beamforms `rf` (`[event][channel][sample]`) on `grid`; envelope in the
/// grid's order.
pub fn beamform(seq: &SequenceDescriptor, grid: &Grid, params: &DasParams, rf: &[i16]) -> Vec<f32> {
    let ns = seq.n_samples as usize;
    let nc = seq.n_channels as usize;
    // (event, sign) of every event the volume sums.
    let events: Vec<(usize, f64)> = if seq.events.len() == 1 {
        vec![(params.event, 1.0)]
    } else {
        (0..seq.events.len())
            .filter_map(|e| match (seq.events[e].role, params.contrast) {
                (TransmitRole::Full, _) => Some((e, 1.0)),
                (_, Contrast::AmplitudeModulation) => Some((e, -1.0)),
                _ => None,
            })
            .collect()
    };
    let event = &seq.events[events[0].0];
    let fir = AnalyticFir::for_sequence(seq, params.envelope_fwhm_mm);
    let spm = seq.sampling_frequency_hz / (seq.speed_of_sound_m_s * 1e3);
    let t0 = seq.t0_s * seq.sampling_frequency_hz;
    let [ax, ay] = event.plane_wave_angles_rad;
    let n = [ax.sin(), ay.sin(), (1.0 - ax.sin().powi(2) - ay.sin().powi(2)).max(0.0).sqrt()];
    let analytic = |e: usize, ch: usize, i: isize| -> (f64, f64) {
        let row = (e * nc + ch) * ns;
        fir.at(&rf[row..row + ns], i)
    };
    let [nx, ny, nz] = grid.dims_usize();
    let mut out = vec![0f32; grid.len()];
    for ix in 0..nx {
        for iy in 0..ny {
            for iz in 0..nz {
                let p = grid.position(ix, iy, iz).0;
                let tx = (n[0] * p[0] + n[1] * p[1] + n[2] * p[2]) * spm - t0;
                let (mut si, mut sq) = (0.0, 0.0);
                for &(ev, sign) in &events {
                    for (ch, &e) in seq.events[ev].rx_channel_elements.iter().enumerate() {
                        let el = seq.probe.element_positions_mm[e as usize];
                        let (dx, dy) = (p[0] - el[0] as f64, p[1] - el[1] as f64);
                        let g = taper((dx.abs() * 2.0 * params.f_number[0] / p[2]) as f32, params.taper_fraction as f32)
                            * taper((dy.abs() * 2.0 * params.f_number[1] / p[2]) as f32, params.taper_fraction as f32);
                        if g == 0.0 {
                            continue;
                        }
                        let tau = tx + (dx * dx + dy * dy + p[2] * p[2]).sqrt() * spm;
                        let i0 = tau.floor();
                        let f = tau - i0;
                        let (a, b) = (analytic(ev, ch, i0 as isize), analytic(ev, ch, i0 as isize + 1));
                        let g = sign * g as f64;
                        si += g * (a.0 * (1.0 - f) + b.0 * f);
                        sq += g * (a.1 * (1.0 - f) + b.1 * f);
                    }
                }
                out[grid.index(ix, iy, iz)] = (si * si + sq * sq).sqrt() as f32;
            }
        }
    }
    out
}
