//! The delay-and-sum inner loop in plain Rust, for any CPU.
//!
//! Same arithmetic as the vector kernel (fixed-point delays, i16 sample
//! pairs, smoothstep apodisation), one lane at a time.

use super::{ACC_PER_CHUNK, CHUNK, ColumnPlan, ELEMENT_BLOCK, FRAC_BITS, FRAC_ONE};
use crate::signal::taper;
use std::ops::Range;

/// Apodisation of one element over one chunk of depths.
#[derive(Clone, Copy, PartialEq)]
pub(crate) enum Aperture {
    /// Outside the aperture at every depth of the chunk: skip the element.
    Outside,
    /// Fully inside at every depth: weight 1.
    Inside,
    /// Somewhere in the taper: weigh each depth.
    Taper,
}

/// Classifies an element against a chunk from its shallowest and deepest
/// lanes (k = 2F/z is largest at the top).
#[inline(always)]
pub(crate) fn aperture(plan: &ColumnPlan, chunk: usize, dx: f32, dy: f32) -> Aperture {
    let (top, bottom) = (chunk * CHUNK, chunk * CHUNK + CHUNK - 1);
    if dx * plan.kx[bottom] >= 1.0 || dy * plan.ky[bottom] >= 1.0 {
        Aperture::Outside
    } else if dx * plan.kx[top] <= 1.0 - plan.taper && dy * plan.ky[top] <= 1.0 - plan.taper {
        Aperture::Inside
    } else {
        Aperture::Taper
    }
}

/// Adds every element's apodised samples to the columns' sums `acc` and,
/// for the CoV beamformer, their squared magnitudes to `power` (same layout).
pub(crate) fn accumulate(plan: &ColumnPlan, analytic: &[i16], cols: Range<usize>, acc: &mut [f32], mut power: Option<&mut [f32]>) {
    let w2 = 2 * plan.window_len;
    let acc_per_col = plan.chunks * ACC_PER_CHUNK;
    let n_el = plan.elements.len();
    for block in (0..n_el).step_by(ELEMENT_BLOCK) {
        let elements = block..(block + ELEMENT_BLOCK).min(n_el);
        for (k, c) in cols.clone().enumerate() {
            let [cx, cy] = plan.columns[c];
            let column_tx = plan.column_tx[c];
            for chunk in 0..plan.chunks {
                let at = k * acc_per_col + chunk * ACC_PER_CHUNK;
                let a = &mut acc[at..][..ACC_PER_CHUNK];
                let mut p = power.as_deref_mut().map(|p| &mut p[at..][..ACC_PER_CHUNK]);
                for e in elements.clone() {
                    let [ex, ey] = plan.elements[e];
                    let (dx, dy) = ((cx - ex).abs(), (cy - ey).abs());
                    let class = aperture(plan, chunk, dx, dy);
                    if class == Aperture::Outside {
                        continue;
                    }
                    let d2 = dx * dx + dy * dy;
                    let row = &analytic[e * w2..(e + 1) * w2];
                    for l in 0..CHUNK {
                        let lane = chunk * CHUNK + l;
                        let r = (d2 + plan.z2[lane]).sqrt();
                        let t = ((plan.tx[lane] + column_tx + r) * FRAC_ONE as f32) as i32;
                        let idx = (t >> FRAC_BITS) as usize;
                        let w = t & (FRAC_ONE - 1);
                        let s = &row[2 * idx..2 * idx + 4];
                        let i = s[0] as i32 * (FRAC_ONE - w) + s[2] as i32 * w;
                        let q = s[1] as i32 * (FRAC_ONE - w) + s[3] as i32 * w;
                        let g = match class {
                            Aperture::Inside => 1.0,
                            _ => taper(dx * plan.kx[lane], plan.taper) * taper(dy * plan.ky[lane], plan.taper),
                        };
                        let (i, q) = (i as f32 * g, q as f32 * g);
                        a[2 * l] += i;
                        a[2 * l + 1] += q;
                        if let Some(p) = p.as_deref_mut() {
                            p[2 * l] += i * i;
                            p[2 * l + 1] += q * q;
                        }
                    }
                }
            }
        }
    }
}
