//! The slow, obvious beamformer: every voxel, every channel, in f64.
//!
//! No fixed point, no tables, no blocking: the analytic signal at the exact
//! round-trip delay, linearly interpolated, apodised by the same f-number
//! taper. Each element's channel is the sum, with signs, of every event
//! that reads it (B-mode: the full transmits; contrast: full - half A -
//! half B), formed per voxel with no composing of channel data first. The
//! fast kernels are tested against it, for delay-and-sum and CoV alike.

use crate::params::{BeamformParams, Beamformer};
use crate::receive::Contrast;
use crate::signal::{Channels, Rate, Signal, cov_value, taper};
use wire::Grid;
use wire::sequence::{SequenceDescriptor, TransmitRole};

/// Beamforms an RF frame (`[event][channel][sample]`) on `grid`; values in
/// the grid's order.
pub fn beamform(seq: &SequenceDescriptor, grid: &Grid, params: &BeamformParams, rf: &[i16]) -> Vec<f32> {
    beamform_channels(seq, grid, params, Channels::Rf(rf))
}

/// The same for RF or IQ channel data (as `params.input` says).
pub fn beamform_channels(seq: &SequenceDescriptor, grid: &Grid, params: &BeamformParams, data: Channels) -> Vec<f32> {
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
    // Per element: the (frame channel, sign) of each event that reads it.
    let mut sources: Vec<(u32, Vec<(usize, f64)>)> = Vec::new();
    for &(ev, sign) in &events {
        for (ch, &e) in seq.events[ev].rx_channel_elements.iter().enumerate() {
            match sources.iter_mut().find(|(el, _)| *el == e) {
                Some((_, rows)) => rows.push((ev * nc + ch, sign)),
                None => sources.push((e, vec![(ev * nc + ch, sign)])),
            }
        }
    }
    let event = &seq.events[events[0].0];
    let rate = Rate::of(seq, params);
    let signal = Signal::new(seq, params, (0, 0));
    let spm = rate.samples_per_mm(seq);
    let t0 = seq.t0_s * rate.hz;
    let n = crate::signal::plane_wave_direction(event.plane_wave_angles_rad);
    let [nx, ny, nz] = grid.dims_usize();
    let mut out = vec![0f32; grid.len()];
    for ix in 0..nx {
        for iy in 0..ny {
            for iz in 0..nz {
                let p = grid.position(ix, iy, iz).0;
                let tx = (n[0] * p[0] + n[1] * p[1] + n[2] * p[2]) * spm - t0;
                let (mut si, mut sq, mut power, mut a1, mut a2) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for (e, rows) in &sources {
                    let el = seq.probe.element_positions_mm[*e as usize];
                    let (dx, dy) = (p[0] - el[0] as f64, p[1] - el[1] as f64);
                    let g = taper((dx.abs() * 2.0 * params.f_number[0] / p[2]) as f32, params.taper_fraction as f32)
                        * taper((dy.abs() * 2.0 * params.f_number[1] / p[2]) as f32, params.taper_fraction as f32);
                    if g == 0.0 {
                        continue;
                    }
                    let g = g as f64;
                    let tau = tx + (dx * dx + dy * dy + p[2] * p[2]).sqrt() * spm;
                    let i0 = tau.floor();
                    let f = tau - i0;
                    // This element's channel, apodised.
                    let (mut ci, mut cq) = (0.0, 0.0);
                    for &(row, sign) in rows {
                        let (a, b) = (signal.at(data, row, ns, i0 as isize), signal.at(data, row, ns, i0 as isize + 1));
                        ci += sign * g * (a.0 * (1.0 - f) + b.0 * f);
                        cq += sign * g * (a.1 * (1.0 - f) + b.1 * f);
                    }
                    si += ci;
                    sq += cq;
                    power += ci * ci + cq * cq;
                    a1 += g;
                    a2 += g * g;
                }
                let s2 = si * si + sq * sq;
                out[grid.index(ix, iy, iz)] = match params.beamformer {
                    Beamformer::Das => s2.sqrt() as f32,
                    Beamformer::Cov => cov_value(s2 as f32, power as f32, [a1 as f32, a2 as f32], params.cov_floor as f32),
                };
            }
        }
    }
    out
}
