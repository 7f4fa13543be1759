//! The delay-and-sum inner loop for x86-64 with AVX2 and FMA.
//!
//! Eight depths of a column at a time. Each lane's fixed-point delay gives a
//! sample index and a weight; one 64-bit gather fetches `(re, im)` of that
//! sample and the next, a byte shuffle pairs the two re and the two im, and
//! one `vpmaddwd` against `(1 - w, w)` interpolates both. The unpacks that
//! duplicate each lane's weight put lanes 0,1,4,5 in one register and
//! 2,3,6,7 in the other, so the accumulators are kept in that order (see
//! `ColumnPlan::lane_iq`).

#![cfg(target_arch = "x86_64")]

use super::portable::{Aperture, aperture};
use super::{ACC_PER_CHUNK, CHUNK, ColumnPlan, ELEMENT_BLOCK, FRAC_ONE};
use std::arch::x86_64::*;
use std::ops::Range;

const VECTORS: usize = CHUNK / 8;

/// Smoothstep taper, eight lanes: 1 inside, 0 at u >= 1.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn taper8(u: __m256, inv_width: __m256) -> __m256 {
    let t = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(_mm256_sub_ps(_mm256_set1_ps(1.0), u), inv_width), _mm256_setzero_ps()), _mm256_set1_ps(1.0));
    _mm256_mul_ps(_mm256_mul_ps(t, t), _mm256_fnmadd_ps(_mm256_set1_ps(2.0), t, _mm256_set1_ps(3.0)))
}

/// One element's delays for one chunk of depths, ready to load and sum.
struct Prepared {
    /// Sample index of each lane, in lane order.
    index: [u32; CHUNK],
    /// Interpolation weights `(1 - w) | w << 16` per lane, one vector per 8 lanes.
    pair: [__m256i; VECTORS],
    /// Apodisation per lane (only read when `tapered`).
    gain: [__m256; VECTORS],
    tapered: bool,
    /// Start of the element's analytic row, in i16.
    row: usize,
}

impl Prepared {
    fn empty() -> Prepared {
        // SAFETY: all-zero bit patterns are valid for integer and float vectors.
        unsafe { std::mem::zeroed() }
    }
}

#[inline]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
fn prepare(
    plan: &ColumnPlan,
    lane0: usize,
    z2: &[__m256; VECTORS],
    tx: &[__m256; VECTORS],
    dx: f32,
    dy: f32,
    class: Aperture,
    row: usize,
    inv_width: __m256,
    out: &mut Prepared,
) {
    let d2 = _mm256_set1_ps(dx * dx + dy * dy);
    for v in 0..VECTORS {
        // r = r2 / sqrt(r2) by rsqrt and one Newton step (23 bits, a few
        // 1/16384 of a sample at 45 mm): vsqrtps is several times slower on
        // many CPUs.
        let r2 = _mm256_add_ps(d2, z2[v]);
        let y = _mm256_rsqrt_ps(r2);
        let r2y = _mm256_mul_ps(r2, y);
        let r = _mm256_mul_ps(_mm256_mul_ps(r2y, _mm256_set1_ps(0.5)), _mm256_fnmadd_ps(r2y, y, _mm256_set1_ps(3.0)));
        let t = _mm256_cvttps_epi32(_mm256_mul_ps(_mm256_add_ps(tx[v], r), _mm256_set1_ps(FRAC_ONE as f32)));
        let w = _mm256_and_si256(t, _mm256_set1_epi32(FRAC_ONE - 1));
        out.pair[v] = _mm256_or_si256(_mm256_sub_epi32(_mm256_set1_epi32(FRAC_ONE), w), _mm256_slli_epi32::<16>(w));
        // SAFETY: index has CHUNK = 8 * VECTORS entries.
        unsafe { _mm256_storeu_si256(out.index.as_mut_ptr().add(8 * v) as *mut __m256i, _mm256_srli_epi32::<14>(t)) };
        if class == Aperture::Taper {
            // SAFETY: lane0 + 8 v + 8 <= kx.len() = chunks * CHUNK.
            let (kx, ky) = unsafe { (_mm256_loadu_ps(plan.kx.as_ptr().add(lane0 + 8 * v)), _mm256_loadu_ps(plan.ky.as_ptr().add(lane0 + 8 * v))) };
            out.gain[v] = _mm256_mul_ps(taper8(_mm256_mul_ps(_mm256_set1_ps(dx), kx), inv_width), taper8(_mm256_mul_ps(_mm256_set1_ps(dy), ky), inv_width));
        }
    }
    out.tapered = class == Aperture::Taper;
    out.row = row;
}

/// Loads each lane's sample pair, interpolates I and Q with one i16
/// multiply-add, and adds them (apodised) to the sums.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn consume<const COV: bool>(
    analytic: &[i16],
    p: &Prepared,
    sum_a: &mut [__m256; VECTORS],
    sum_b: &mut [__m256; VECTORS],
    pow_a: &mut [__m256; VECTORS],
    pow_b: &mut [__m256; VECTORS],
) {
    let shuffle = _mm256_setr_epi8(0, 1, 4, 5, 2, 3, 6, 7, 8, 9, 12, 13, 10, 11, 14, 15, 0, 1, 4, 5, 2, 3, 6, 7, 8, 9, 12, 13, 10, 11, 14, 15);
    // SAFETY: the plan's window guarantees index + 1 < window_len for every
    // lane, and the row starts at a multiple of 2 * window_len inside analytic.
    let base = unsafe { analytic.as_ptr().add(p.row) } as *const i32;
    for v in 0..VECTORS {
        let i = &p.index[8 * v..8 * v + 8];
        // Sample pairs are 4 bytes: index k is the k-th i32 of the row.
        let at = |k: usize| unsafe { (base.add(i[k] as usize) as *const i64).read_unaligned() };
        let g_a = _mm256_set_epi64x(at(5), at(4), at(1), at(0));
        let g_b = _mm256_set_epi64x(at(7), at(6), at(3), at(2));
        let iq_a = _mm256_cvtepi32_ps(_mm256_madd_epi16(_mm256_shuffle_epi8(g_a, shuffle), _mm256_unpacklo_epi32(p.pair[v], p.pair[v])));
        let iq_b = _mm256_cvtepi32_ps(_mm256_madd_epi16(_mm256_shuffle_epi8(g_b, shuffle), _mm256_unpackhi_epi32(p.pair[v], p.pair[v])));
        if COV {
            let (iq_a, iq_b) = if p.tapered {
                (_mm256_mul_ps(iq_a, _mm256_unpacklo_ps(p.gain[v], p.gain[v])), _mm256_mul_ps(iq_b, _mm256_unpackhi_ps(p.gain[v], p.gain[v])))
            } else {
                (iq_a, iq_b)
            };
            sum_a[v] = _mm256_add_ps(sum_a[v], iq_a);
            sum_b[v] = _mm256_add_ps(sum_b[v], iq_b);
            pow_a[v] = _mm256_fmadd_ps(iq_a, iq_a, pow_a[v]);
            pow_b[v] = _mm256_fmadd_ps(iq_b, iq_b, pow_b[v]);
        } else if p.tapered {
            sum_a[v] = _mm256_fmadd_ps(iq_a, _mm256_unpacklo_ps(p.gain[v], p.gain[v]), sum_a[v]);
            sum_b[v] = _mm256_fmadd_ps(iq_b, _mm256_unpackhi_ps(p.gain[v], p.gain[v]), sum_b[v]);
        } else {
            sum_a[v] = _mm256_add_ps(sum_a[v], iq_a);
            sum_b[v] = _mm256_add_ps(sum_b[v], iq_b);
        }
    }
}

/// Adds every element's apodised samples to the columns' sums `acc` and,
/// for the CoV beamformer, their squared magnitudes to `power` (same layout).
///
/// # Safety
/// The CPU must support AVX2 and FMA; `acc` (and `power`) must hold the
/// columns' chunks.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn accumulate(plan: &ColumnPlan, analytic: &[i16], cols: Range<usize>, acc: &mut [f32], power: Option<&mut [f32]>) {
    match power {
        // SAFETY: the caller's guarantees, passed on.
        Some(p) => unsafe { accumulate_sums::<true>(plan, analytic, cols, acc, p) },
        None => unsafe { accumulate_sums::<false>(plan, analytic, cols, acc, &mut []) },
    }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_sums<const COV: bool>(plan: &ColumnPlan, analytic: &[i16], cols: Range<usize>, acc: &mut [f32], power: &mut [f32]) {
    let w2 = 2 * plan.window_len;
    let acc_per_col = plan.chunks * ACC_PER_CHUNK;
    let n_el = plan.elements.len();
    let inv_width = _mm256_set1_ps(if plan.taper > 0.0 { 1.0 / plan.taper } else { 1e9 });
    assert!(acc.len() >= cols.len() * acc_per_col);
    assert!(!COV || power.len() >= cols.len() * acc_per_col);
    assert!(analytic.len() >= n_el * w2);

    for block in (0..n_el).step_by(ELEMENT_BLOCK) {
        let elements = block..(block + ELEMENT_BLOCK).min(n_el);
        for (k, c) in cols.clone().enumerate() {
            let [cx, cy] = plan.columns[c];
            let column_tx = _mm256_set1_ps(plan.column_tx[c]);
            for chunk in 0..plan.chunks {
                let lane0 = chunk * CHUNK;
                // SAFETY (whole block): lane0 + 32 <= z2/tx/kx/ky lengths
                // (chunks * CHUNK); the accumulator slot is inside acc (asserted
                // above); gather offsets are sample indices inside the window
                // by construction of the plan, and each row holds w2 i16.
                unsafe {
                    let a = acc.as_mut_ptr().add(k * acc_per_col + chunk * ACC_PER_CHUNK);
                    let pw = if COV { power.as_mut_ptr().add(k * acc_per_col + chunk * ACC_PER_CHUNK) } else { std::ptr::null_mut() };
                    let mut sum_a = [_mm256_setzero_ps(); VECTORS];
                    let mut sum_b = [_mm256_setzero_ps(); VECTORS];
                    let mut pow_a = [_mm256_setzero_ps(); VECTORS];
                    let mut pow_b = [_mm256_setzero_ps(); VECTORS];
                    let mut z2 = [_mm256_setzero_ps(); VECTORS];
                    let mut tx = [_mm256_setzero_ps(); VECTORS];
                    for v in 0..VECTORS {
                        sum_a[v] = _mm256_loadu_ps(a.add(16 * v));
                        sum_b[v] = _mm256_loadu_ps(a.add(16 * v + 8));
                        if COV {
                            pow_a[v] = _mm256_loadu_ps(pw.add(16 * v));
                            pow_b[v] = _mm256_loadu_ps(pw.add(16 * v + 8));
                        }
                        z2[v] = _mm256_loadu_ps(plan.z2.as_ptr().add(lane0 + 8 * v));
                        tx[v] = _mm256_add_ps(_mm256_loadu_ps(plan.tx.as_ptr().add(lane0 + 8 * v)), column_tx);
                    }
                    // Software pipelined: element e+1's delays are computed
                    // while element e's samples are loaded and summed, so the
                    // long chain (distance, delay, index, load, multiply-add)
                    // of one element overlaps the next.
                    let mut cur = Prepared::empty();
                    let mut next = Prepared::empty();
                    let mut have = false;
                    for e in elements.clone() {
                        let [ex, ey] = plan.elements[e];
                        let (dx, dy) = ((cx - ex).abs(), (cy - ey).abs());
                        let class = aperture(plan, chunk, dx, dy);
                        if class == Aperture::Outside {
                            continue;
                        }
                        prepare(plan, lane0, &z2, &tx, dx, dy, class, e * w2, inv_width, &mut next);
                        if have {
                            consume::<COV>(analytic, &cur, &mut sum_a, &mut sum_b, &mut pow_a, &mut pow_b);
                        }
                        std::mem::swap(&mut cur, &mut next);
                        have = true;
                    }
                    if have {
                        consume::<COV>(analytic, &cur, &mut sum_a, &mut sum_b, &mut pow_a, &mut pow_b);
                    }
                    for v in 0..VECTORS {
                        _mm256_storeu_ps(a.add(16 * v), sum_a[v]);
                        _mm256_storeu_ps(a.add(16 * v + 8), sum_b[v]);
                        if COV {
                            _mm256_storeu_ps(pw.add(16 * v), pow_a[v]);
                            _mm256_storeu_ps(pw.add(16 * v + 8), pow_b[v]);
                        }
                    }
                }
            }
        }
    }
}
