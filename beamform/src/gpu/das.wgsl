// The GPU engine's two passes over one frame (see mod.rs):
// `analytic` turns each virtual channel's window of RF into its analytic
// signal (the CPU's FIR, composed from the frame's rows on the way);
// `beamform` sums, for every voxel, the analytic signal of every channel
// at the voxel's round-trip delay, linearly interpolated and apodised, as
// the reference beamformer does (reference.rs), in f32.

// Scalars only: no padding rules between the host's struct and this one.
struct Params {
    n_channels: u32,
    n_samples: u32,
    // First analytic output sample the window holds, and its length.
    window_lo: i32,
    window_len: u32,
    upsample: u32,
    // Frame rows per virtual channel: 1 (B-mode) or 3 (AM: full, half A, half B).
    rows_per_channel: u32,
    nx: u32,
    ny: u32,
    nz: u32,
    // What a voxel's value is: 0 magnitude, 1 CoV, 2 the complex sum.
    mode: u32,
    // Workgroups along x of a dispatch (a dispatch is at most 65535 wide).
    groups_x: u32,
    _pad0: u32,
    // The plane wave's direction, and the delay (samples) every voxel's
    // transmit path is counted from: t0 plus the window's start.
    dir_x: f32,
    dir_y: f32,
    dir_z: f32,
    delay_origin: f32,
    // 2 F on each axis, the taper's share and the CoV floor.
    two_f_x: f32,
    two_f_y: f32,
    taper: f32,
    cov_floor: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
// The frame's i16 samples, two to a word, [event][channel][sample].
@group(0) @binding(1) var<storage, read> rf: array<u32>;
// Per virtual channel, its frame rows (-1: none).
@group(0) @binding(2) var<storage, read> rows: array<i32>;
// The FIR: per output phase (re first, re count, im first, im count), then
// each tap's input offset and weight.
@group(0) @binding(3) var<storage, read> phases: array<vec4<u32>>;
@group(0) @binding(4) var<storage, read> tap_offsets: array<i32>;
@group(0) @binding(5) var<storage, read> tap_weights: array<f32>;
// [channel][window sample] (re, im).
@group(0) @binding(6) var<storage, read_write> analytic: array<vec2<f32>>;
// Per channel, its element's (x, y), samples.
@group(0) @binding(7) var<storage, read> elements: array<vec2<f32>>;
// The voxels' x, then y, then z positions, samples.
@group(0) @binding(8) var<storage, read> axes: array<f32>;
// One value per voxel (two for the complex sum), in the grid's order.
@group(0) @binding(9) var<storage, read_write> voxels: array<f32>;

fn invocation(id: vec3<u32>) -> u32 {
    return id.x + id.y * params.groups_x * 64u;
}

// Sample j of frame row `row`, sign-extended from its half of a word.
fn sample(row: i32, j: i32) -> f32 {
    let at = u32(row) * params.n_samples + u32(j);
    let word = rf[at >> 1u];
    if (at & 1u) == 0u {
        return f32(bitcast<i32>(word << 16u) >> 16u);
    }
    return f32(bitcast<i32>(word) >> 16u);
}

// Input sample j of virtual channel ch: its full transmit's row, less the
// halves' rows for AM (zero outside the record).
fn channel(ch: u32, j: i32) -> f32 {
    if j < 0 || j >= i32(params.n_samples) {
        return 0.0;
    }
    let first = ch * params.rows_per_channel;
    var v = sample(rows[first], j);
    for (var r = 1u; r < params.rows_per_channel; r++) {
        let row = rows[first + r];
        if row >= 0 {
            v -= sample(row, j);
        }
    }
    return v;
}

@compute @workgroup_size(64)
fn analytic_signal(@builtin(global_invocation_id) id: vec3<u32>) {
    let at = invocation(id);
    if at >= params.n_channels * params.window_len {
        return;
    }
    let ch = at / params.window_len;
    let i = params.window_lo + i32(at % params.window_len);
    // Output sample i = upsample * n + p reads around input sample n.
    let u = i32(params.upsample);
    let n = select(i / u, (i - u + 1) / u, i < 0);
    let phase = phases[u32(i - n * u)];
    var re = 0.0;
    for (var t = phase.x; t < phase.x + phase.y; t++) {
        re += tap_weights[t] * channel(ch, n - tap_offsets[t]);
    }
    var im = 0.0;
    for (var t = phase.z; t < phase.z + phase.w; t++) {
        im += tap_weights[t] * channel(ch, n - tap_offsets[t]);
    }
    analytic[at] = vec2<f32>(re, im);
}

// The receive apodisation: 1 inside, a smoothstep to 0 at u = 1 (signal.rs).
fn taper(u: f32) -> f32 {
    if params.taper <= 0.0 {
        return select(0.0, 1.0, u < 1.0);
    }
    let t = clamp((1.0 - u) / params.taper, 0.0, 1.0);
    return t * t * (3.0 - 2.0 * t);
}

// The CoV value from the sums (signal.rs, cov_value).
fn cov_value(s2: f32, q: f32, a1: f32, a2: f32) -> f32 {
    let pairs = a1 * a1 - a2;
    if !(pairs > 1e-6 * a2) {
        return sqrt(s2);
    }
    let power = q / a2;
    let covariance = (s2 - q) / pairs;
    if !(covariance > 0.0) {
        return 0.0;
    }
    let incoherent = max(power - covariance, 0.0);
    return sqrt(s2) * covariance / (incoherent + params.cov_floor * power);
}

@compute @workgroup_size(64)
fn beamform(@builtin(global_invocation_id) id: vec3<u32>) {
    let v = invocation(id);
    if v >= params.nx * params.ny * params.nz {
        return;
    }
    let iz = v % params.nz;
    let iy = (v / params.nz) % params.ny;
    let ix = v / (params.nz * params.ny);
    let x = axes[ix];
    let y = axes[params.nx + iy];
    let z = axes[params.nx + params.ny + iz];
    let transmit = params.dir_x * x + params.dir_y * y + params.dir_z * z - params.delay_origin;
    let z2 = z * z;
    let kx = params.two_f_x / z;
    let ky = params.two_f_y / z;
    let last = i32(params.window_len) - 1;
    var s = vec2<f32>(0.0, 0.0);
    var power = 0.0;
    var a1 = 0.0;
    var a2 = 0.0;
    for (var e = 0u; e < params.n_channels; e++) {
        let d = vec2<f32>(x, y) - elements[e];
        let g = taper(abs(d.x) * kx) * taper(abs(d.y) * ky);
        if g == 0.0 {
            continue;
        }
        let tau = transmit + sqrt(dot(d, d) + z2);
        let i0 = floor(tau);
        let f = tau - i0;
        let k = i32(i0);
        var c = vec2<f32>(0.0, 0.0);
        if k >= 0 && k < last {
            let row = e * params.window_len + u32(k);
            c = g * mix(analytic[row], analytic[row + 1u], f);
        }
        s += c;
        power += dot(c, c);
        a1 += g;
        a2 += g * g;
    }
    switch params.mode {
        case 1u: {
            voxels[v] = cov_value(dot(s, s), power, a1, a2);
        }
        case 2u: {
            voxels[2u * v] = s.x;
            voxels[2u * v + 1u] = s.y;
        }
        default: {
            voxels[v] = length(s);
        }
    }
}
