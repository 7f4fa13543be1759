//! What this CPU can do at most for the beamformer's inner loops: each
//! loop alone, its data in L1, nothing else (no delays, no apodisation, no
//! filter), on one and on every core. Printed as voxel-element pairs per
//! second, to set the kernels' figures against.
//!
//! - lattice pairs: per 8 pairs one broadcast weight pair, two 256-bit loads
//!   of i16 sample pairs (I and Q), two `vpmaddwd`, two i32 adds (the
//!   lattice delay-and-sum's loop);
//! - lattice f32: per 8 pairs four 256-bit loads and four FMAs (the CoV
//!   lattice loop, and the delay-and-sum one before the pairs);
//! - gather: one 8-lane 32-bit gather of sample pairs at arbitrary offsets,
//!   one `vpmaddwd`, one add: the I of 8 voxel-element pairs. The column
//!   kernel needs I and Q of each pair (a 64-bit load), so its ceiling is
//!   half this rate.

use std::time::Instant;

const BUFFER_I16: usize = 8192; // 16 kB: L1-resident
const TAPS: usize = 4096;
const REPEATS: usize = 2000;

#[cfg(target_arch = "x86_64")]
mod loops {
    use super::*;
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx2")]
    pub unsafe fn pairs(buf: &[i16], offsets: &[u32], weights: i32) -> i32 {
        unsafe {
            let w = _mm256_set1_epi32(weights);
            let (mut a, mut b, mut c, mut d) = (_mm256_setzero_si256(), _mm256_setzero_si256(), _mm256_setzero_si256(), _mm256_setzero_si256());
            for _ in 0..REPEATS {
                for o in offsets.chunks_exact(2) {
                    let p = buf.as_ptr().add(o[0] as usize) as *const __m256i;
                    let q = buf.as_ptr().add(o[1] as usize) as *const __m256i;
                    a = _mm256_add_epi32(a, _mm256_madd_epi16(_mm256_loadu_si256(p), w));
                    b = _mm256_add_epi32(b, _mm256_madd_epi16(_mm256_loadu_si256(p.add(2)), w));
                    c = _mm256_add_epi32(c, _mm256_madd_epi16(_mm256_loadu_si256(q), w));
                    d = _mm256_add_epi32(d, _mm256_madd_epi16(_mm256_loadu_si256(q.add(2)), w));
                }
            }
            let s = _mm256_add_epi32(_mm256_add_epi32(a, b), _mm256_add_epi32(c, d));
            _mm256_extract_epi32::<0>(s)
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn floats(buf: &[f32], offsets: &[u32]) -> f32 {
        unsafe {
            let (w0, w1) = (_mm256_set1_ps(0.25), _mm256_set1_ps(0.75));
            let mut acc = [_mm256_setzero_ps(); 4];
            for _ in 0..REPEATS {
                for &o in offsets {
                    let p = buf.as_ptr().add(o as usize);
                    acc[0] = _mm256_fmadd_ps(w0, _mm256_loadu_ps(p), acc[0]);
                    acc[1] = _mm256_fmadd_ps(w0, _mm256_loadu_ps(p.add(8)), acc[1]);
                    acc[2] = _mm256_fmadd_ps(w1, _mm256_loadu_ps(p.add(96)), acc[2]);
                    acc[3] = _mm256_fmadd_ps(w1, _mm256_loadu_ps(p.add(104)), acc[3]);
                }
            }
            let s = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
            _mm256_cvtss_f32(s)
        }
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn gathers(buf: &[i16], offsets: &[u32], weights: i32) -> i32 {
        unsafe {
            let w = _mm256_set1_epi32(weights);
            let (mut a, mut b) = (_mm256_setzero_si256(), _mm256_setzero_si256());
            for _ in 0..REPEATS {
                for o in offsets.chunks_exact(16) {
                    let i0 = _mm256_loadu_si256(o.as_ptr() as *const __m256i);
                    let i1 = _mm256_loadu_si256(o.as_ptr().add(8) as *const __m256i);
                    let g0 = _mm256_i32gather_epi32::<2>(buf.as_ptr() as *const i32, i0);
                    let g1 = _mm256_i32gather_epi32::<2>(buf.as_ptr() as *const i32, i1);
                    a = _mm256_add_epi32(a, _mm256_madd_epi16(g0, w));
                    b = _mm256_add_epi32(b, _mm256_madd_epi16(g1, w));
                }
            }
            _mm256_extract_epi32::<0>(_mm256_add_epi32(a, b))
        }
    }
}

/// Pairs per second of `f` (which does `pairs_per_call` pairs), on `threads` threads at once.
fn rate(threads: usize, pairs_per_call: f64, f: impl Fn() -> i64 + Sync) -> f64 {
    let mut best = 0f64;
    for _ in 0..5 {
        let start = Instant::now();
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(|| std::hint::black_box(f()));
            }
        });
        best = best.max(threads as f64 * pairs_per_call / start.elapsed().as_secs_f64());
    }
    best
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        if !std::arch::is_x86_feature_detected!("avx2") || !std::arch::is_x86_feature_detected!("fma") {
            println!("ceiling: this CPU has no AVX2/FMA; nothing to measure");
            return;
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let buf16: Vec<i16> = (0..BUFFER_I16 + 64).map(|i| (i % 1000) as i16).collect();
        let buf32: Vec<f32> = (0..BUFFER_I16 / 2 + 128).map(|i| i as f32).collect();
        // Offsets spread over the buffer, 4-byte aligned as sample pairs are.
        let mut x = 7u32;
        let mut offsets = |n: usize, span: usize, align: u32| -> Vec<u32> {
            (0..n)
                .map(|_| {
                    x = x.wrapping_mul(1664525).wrapping_add(1013904223);
                    ((x >> 8) % span as u32) / align * align
                })
                .collect()
        };
        let pair_offsets = offsets(TAPS, BUFFER_I16 - 64, 2);
        let float_offsets = offsets(TAPS, BUFFER_I16 / 2 - 128, 2);
        let gather_offsets = offsets(TAPS * 8, BUFFER_I16 / 2 - 2, 1);
        let weights = 3000 | (1000 << 16);
        // SAFETY (all three): AVX2 and FMA checked above; every offset
        // leaves room for its loads inside the buffers.
        type Case<'a> = (&'a str, f64, Box<dyn Fn() -> i64 + Sync + 'a>);
        let cases: [Case; 3] = [
            (
                "lattice pairs (i16 madd, 2 loads per 8 pairs)",
                (TAPS * REPEATS * 8) as f64,
                Box::new(|| unsafe { loops::pairs(&buf16, &pair_offsets, weights) } as i64),
            ),
            ("lattice f32 (4 loads + 4 FMA per 8 pairs)", (TAPS * REPEATS * 8) as f64, Box::new(|| unsafe { loops::floats(&buf32, &float_offsets) } as i64)),
            (
                "gather (8-lane gather + madd: I of 8 pairs; I and Q at half this)",
                (TAPS * 8 * REPEATS) as f64,
                Box::new(|| unsafe { loops::gathers(&buf16, &gather_offsets, weights) } as i64),
            ),
        ];
        for (name, pairs, f) in cases {
            let one = rate(1, pairs, &f);
            let all = rate(cores, pairs, &f);
            println!("ceiling {name}: {one:.2e} pairs/s on 1 core, {all:.2e} on {cores}");
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    println!("ceiling: x86-64 only");
}
