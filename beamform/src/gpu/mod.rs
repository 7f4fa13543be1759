//! The GPU engine: delay-and-sum on any grid, a voxel per invocation,
//! through wgpu (Vulkan, Metal or DX12 from one WGSL source, `das.wgsl`).
//!
//! Planned once per grid ([`GpuPlan::new`]): the voxels' axes and the
//! elements' positions in samples, the analytic FIR's taps and, per virtual
//! channel, the frame rows it is composed from (one, or AM's three), all
//! uploaded and kept on the device. Per frame: the RF frame is written
//! once into a device buffer, straight from the caller's slice (the stage's
//! shared-memory sample), then two passes run on the device:
//! 1. the analytic signal of each channel over the plan's window (the CPU's
//!    FIR with the same taps, AM's `full - (half A + half B)` composed on
//!    the way, since both are linear);
//! 2. per voxel, the sum over channels of the analytic signal at the
//!    round-trip delay, linearly interpolated, with the f-number taper, as
//!    [`crate::reference`] does (DAS magnitude, CoV, or the complex sum).
//!
//! It computes in f32 throughout, without the CPU kernels' fixed-point
//! delays and i16 rows, so it sits closer to the reference than they do.
//! IQ channel data (offline only) are brought to their analytic rows on the
//! host, which the device then beamforms.
//!
//! A device lost or an error from the driver makes every later frame fail
//! with [`BeamformError::Gpu`]: the stage exits and the supervisor brings
//! back a CPU beamformer (see the stage's `--inject-fault gpu-lost@S`).

use crate::error::BeamformError;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};
use wgpu::util::DeviceExt;
use wire::Grid;
use wire::config::Device;

/// Invocations per workgroup (`@workgroup_size` in das.wgsl).
const WORKGROUP: u32 = 64;
/// A dispatch is at most this many workgroups along an axis.
const MAX_GROUPS_X: u32 = 65535;
/// How long a frame's work may take before the device is taken for hung.
const DEVICE_TIMEOUT: Duration = Duration::from_secs(20);

/// An open GPU: the device, its queue, what it is, and what went wrong.
pub struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    /// The first error the driver reported (validation, out of memory,
    /// internal), or why the device was lost.
    failure: Arc<Mutex<Option<String>>>,
    lost: Arc<AtomicBool>,
}

impl Gpu {
    /// The adapter's name and backend, as reports give it.
    pub fn adapter(&self) -> String {
        format!("{} ({:?}, {:?})", self.info.name, self.info.device_type, self.info.backend)
    }

    /// Whether the adapter is a CPU in software (lavapipe, WARP, SwiftShader).
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// Loses the device on purpose, as a driver reset would: every later
    /// frame fails (the stage's fault injection, and its test).
    pub fn lose(&self) {
        self.device.destroy();
    }

    fn check(&self) -> Result<(), BeamformError> {
        if let Some(why) = self.failure.lock().unwrap_or_else(|e| e.into_inner()).clone() {
            return Err(BeamformError::Gpu(why));
        }
        if self.lost.load(Ordering::Acquire) {
            return Err(BeamformError::Gpu("the device was lost".into()));
        }
        Ok(())
    }

    fn wait(&self) -> Result<(), BeamformError> {
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: Some(DEVICE_TIMEOUT) })
            .map_err(|e| BeamformError::Gpu(format!("waiting for the device: {e}")))?;
        self.check()
    }
}

/// Refuses a plan one of whose `buffers` (what, bytes) is larger than the
/// device binds or allocates as one buffer, naming the limit.
fn fits(buffers: &[(&str, u64)], limits: &wgpu::Limits) -> Result<(), BeamformError> {
    let limit = limits.max_storage_buffer_binding_size.min(limits.max_buffer_size);
    match buffers.iter().find(|(_, bytes)| *bytes > limit) {
        Some((what, bytes)) => Err(BeamformError::Gpu(format!(
            "{what} take {} MiB, over the device's {} MiB a buffer (max_storage_buffer_binding_size): beamform a smaller grid, or on the CPU",
            bytes.div_ceil(1 << 20),
            limit >> 20
        ))),
        None => Ok(()),
    }
}

/// How adapters are ranked: hardware first, a software device last.
fn rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// The system's adapters, best first (see [`rank`]).
fn adapters() -> Vec<wgpu::Adapter> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    adapters.sort_by_key(|a| rank(a.get_info().device_type));
    adapters
}

const NO_ADAPTER: &str = "no GPU adapter found (Vulkan, Metal or DX12): install the GPU's driver, or Mesa's lavapipe \
                          (Debian: mesa-vulkan-drivers) for a software one, or set beamform.device = \"cpu\"";

/// The adapter `device` would beamform on, by name, without opening it
/// (what `supervisor start` checks before any stage runs): `Gpu` any, an
/// error when there is none; `Auto` a hardware one, None when there is
/// none; `Cpu` None.
pub fn find(device: Device) -> Result<Option<String>, BeamformError> {
    if device == Device::Cpu {
        return Ok(None);
    }
    let best = adapters().into_iter().next().map(|a| a.get_info());
    match (device, best) {
        (Device::Gpu, None) => Err(BeamformError::Gpu(NO_ADAPTER.into())),
        (Device::Gpu, Some(info)) => Ok(Some(info.name)),
        (_, Some(info)) if info.device_type != wgpu::DeviceType::Cpu => Ok(Some(info.name)),
        _ => Ok(None),
    }
}

fn open_best() -> Result<Arc<Gpu>, String> {
    let Some(adapter) = adapters().into_iter().next() else {
        return Err(NO_ADAPTER.into());
    };
    let info = adapter.get_info();
    let descriptor = wgpu::DeviceDescriptor { label: Some("beamform"), required_limits: adapter.limits(), ..Default::default() };
    let (device, queue) = pollster::block_on(adapter.request_device(&descriptor)).map_err(|e| format!("opening {}: {e}", info.name))?;
    let failure: Arc<Mutex<Option<String>>> = Arc::default();
    let lost = Arc::new(AtomicBool::new(false));
    {
        let failure = failure.clone();
        // The default handler panics; a failing device is an error a frame returns.
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            failure.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert_with(|| e.to_string());
        }));
    }
    {
        let lost = lost.clone();
        let failure = failure.clone();
        device.set_device_lost_callback(move |reason, message| {
            lost.store(true, Ordering::Release);
            failure.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert_with(|| format!("the device was lost ({reason:?}): {message}"));
        });
    }
    Ok(Arc::new(Gpu { device, queue, info, failure, lost }))
}

impl Gpu {
    /// A context of its own on the best adapter, not the process's shared
    /// one (see [`open`]).
    pub fn open_own() -> Result<Arc<Gpu>, BeamformError> {
        open_best().map_err(BeamformError::Gpu)
    }
}

/// The process's GPU for `device`: `Gpu` takes the best adapter there is
/// (a software one too), `Auto` a hardware one only (None: use the CPU);
/// `Cpu` is None. Opened once per process.
pub fn open(device: Device) -> Result<Option<Arc<Gpu>>, BeamformError> {
    static GPU: OnceLock<Result<Arc<Gpu>, String>> = OnceLock::new();
    if device == Device::Cpu {
        return Ok(None);
    }
    let gpu = GPU.get_or_init(open_best);
    match (device, gpu) {
        (Device::Gpu, Ok(gpu)) => Ok(Some(gpu.clone())),
        (Device::Gpu, Err(why)) => Err(BeamformError::Gpu(why.clone())),
        (_, Ok(gpu)) if !gpu.is_software() => Ok(Some(gpu.clone())),
        _ => Ok(None),
    }
}

/// The plan's scalars, as `Params` in das.wgsl (every field 4 bytes).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n_channels: u32,
    n_samples: u32,
    window_lo: i32,
    window_len: u32,
    upsample: u32,
    rows_per_channel: u32,
    nx: u32,
    ny: u32,
    nz: u32,
    mode: u32,
    groups_x: u32,
    _pad0: u32,
    dir_x: f32,
    dir_y: f32,
    dir_z: f32,
    delay_origin: f32,
    two_f_x: f32,
    two_f_y: f32,
    taper: f32,
    cov_floor: f32,
}

/// What a voxel's value is (`Params::mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Mode {
    Magnitude = 0,
    Cov = 1,
    Complex = 2,
}

/// Where a plan's analytic rows come from.
pub(crate) enum Rows<'a> {
    /// The whole RF frame (`[event][channel][sample]` i16): the device
    /// runs the FIR.
    Frame(&'a [i16]),
    /// Analytic rows made on the host: `[channel][window]` (re, im).
    Analytic(&'a [f32]),
}

/// How long the last frame took, ms, measured on the host around each
/// step (waiting for the device after each).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GpuTimings {
    /// Writing the frame into the device's buffer.
    pub upload_ms: f64,
    /// The analytic and delay-and-sum passes.
    pub kernel_ms: f64,
    /// Copying the voxels back to the host.
    pub readback_ms: f64,
}

/// What every plan on the GPU needs to know of its grid and sequence.
pub(crate) struct Layout<'a> {
    pub grid: &'a Grid,
    /// Per virtual channel, its element's (x, y), samples.
    pub elements: Vec<[f32; 2]>,
    /// Frame rows per virtual channel, `rows_per_channel` each.
    pub rows: Vec<i32>,
    pub rows_per_channel: usize,
    /// i16 values in one frame.
    pub frame_len: usize,
    pub n_samples: usize,
    pub window: (isize, usize),
    /// The FIR for RF frames (phases, offsets, weights) and its upsampling.
    pub taps: (Vec<[u32; 4]>, Vec<i32>, Vec<f32>),
    pub upsample: usize,
    pub samples_per_mm: f64,
    /// The plane wave's direction and t0, samples.
    pub direction: [f64; 3],
    pub t0_samples: f64,
    pub f_number: [f64; 2],
    pub taper: f64,
    pub cov_floor: f64,
}

/// A grid's buffers and pipelines on the device.
pub struct GpuPlan {
    gpu: Arc<Gpu>,
    params: Params,
    params_buf: wgpu::Buffer,
    rf: wgpu::Buffer,
    analytic: wgpu::Buffer,
    voxels: wgpu::Buffer,
    readback: wgpu::Buffer,
    analytic_pass: (wgpu::ComputePipeline, wgpu::BindGroup),
    beamform_pass: (wgpu::ComputePipeline, wgpu::BindGroup),
    frame_len: usize,
    n_voxels: usize,
    /// One frame at a time: the buffers are the plan's.
    busy: Mutex<GpuTimings>,
}

/// Workgroups along x and y for `n` invocations.
fn groups(n: usize) -> (u32, u32) {
    let total = (n as u64).div_ceil(WORKGROUP as u64).max(1);
    let x = total.min(MAX_GROUPS_X as u64);
    (x as u32, total.div_ceil(x) as u32)
}

impl GpuPlan {
    pub(crate) fn new(gpu: Arc<Gpu>, layout: Layout) -> Result<GpuPlan, BeamformError> {
        gpu.check()?;
        let device = &gpu.device;
        let spm = layout.samples_per_mm;
        let [nx, ny, nz] = layout.grid.dims_usize();
        let mut axes = Vec::with_capacity(nx + ny + nz);
        for (a, n) in [nx, ny, nz].into_iter().enumerate() {
            axes.extend((0..n).map(|i| ((layout.grid.origin_mm.0[a] + i as f64 * layout.grid.spacing_mm[a]) * spm) as f32));
        }
        let (window_lo, window_len) = layout.window;
        let n_channels = layout.elements.len();
        let n_voxels = layout.grid.len();
        let params = Params {
            n_channels: n_channels as u32,
            n_samples: layout.n_samples as u32,
            window_lo: window_lo as i32,
            window_len: window_len as u32,
            upsample: layout.upsample as u32,
            rows_per_channel: layout.rows_per_channel as u32,
            nx: nx as u32,
            ny: ny as u32,
            nz: nz as u32,
            mode: Mode::Magnitude as u32,
            groups_x: 0,
            _pad0: 0,
            dir_x: layout.direction[0] as f32,
            dir_y: layout.direction[1] as f32,
            dir_z: layout.direction[2] as f32,
            delay_origin: (layout.t0_samples + window_lo as f64) as f32,
            two_f_x: (2.0 * layout.f_number[0]) as f32,
            two_f_y: (2.0 * layout.f_number[1]) as f32,
            taper: layout.taper as f32,
            cov_floor: layout.cov_floor as f32,
        };
        let analytic_bytes = (n_channels * window_len * 8) as u64;
        let voxel_bytes = (n_voxels * 8) as u64;
        let rf_bytes = (layout.frame_len.div_ceil(2) * 4) as u64;
        fits(&[("the channels' analytic rows", analytic_bytes), ("the volume", voxel_bytes), ("the frame", rf_bytes)], &device.limits())?;
        let storage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        // Every binding needs at least a word.
        let init = |label: &str, bytes: &[u8]| {
            let padded;
            let contents = if bytes.len() < 4 {
                padded = [0u8; 4];
                &padded[..]
            } else {
                bytes
            };
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents, usage: storage })
        };
        let empty = |label: &str, bytes: u64, usage| {
            device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size: bytes.max(4), usage, mapped_at_creation: false })
        };
        let scope = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let params_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("params"),
            contents: bytemuck::bytes_of(&params),
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        });
        let rf = empty("rf", rf_bytes, storage);
        let rows = init("rows", bytemuck::cast_slice(&layout.rows));
        let (phases, offsets, weights) = &layout.taps;
        let phases = init("phases", bytemuck::cast_slice(phases));
        let offsets = init("tap offsets", bytemuck::cast_slice(offsets));
        let weights = init("tap weights", bytemuck::cast_slice(weights));
        let analytic = empty("analytic", analytic_bytes, storage);
        let elements = init("elements", bytemuck::cast_slice(&layout.elements));
        let axes = init("axes", bytemuck::cast_slice(&axes));
        let voxels = empty("voxels", voxel_bytes, storage | wgpu::BufferUsages::COPY_SRC);
        let readback = empty("readback", voxel_bytes, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(BeamformError::Gpu(format!("allocating the plan's buffers: {e}")));
        }

        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device
            .create_shader_module(wgpu::ShaderModuleDescriptor { label: Some("das.wgsl"), source: wgpu::ShaderSource::Wgsl(include_str!("das.wgsl").into()) });
        if pollster::block_on(scope.pop()).is_some() {
            let info = pollster::block_on(module.get_compilation_info());
            let messages: Vec<String> = info
                .messages
                .iter()
                .map(|m| format!("{:?} at {:?}: {}", m.message_type, m.location.map(|l| (l.line_number, l.line_position)), m.message))
                .collect();
            return Err(BeamformError::Gpu(format!("das.wgsl does not compile on {}: {}", gpu.info.name, messages.join("; "))));
        }
        let pass = |entry: &str, buffers: &[(u32, &wgpu::Buffer)]| {
            let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: None,
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            });
            let entries: Vec<wgpu::BindGroupEntry> =
                buffers.iter().map(|&(binding, b)| wgpu::BindGroupEntry { binding, resource: b.as_entire_binding() }).collect();
            let group =
                device.create_bind_group(&wgpu::BindGroupDescriptor { label: Some(entry), layout: &pipeline.get_bind_group_layout(0), entries: &entries });
            (pipeline, group)
        };
        let analytic_pass = pass("analytic_signal", &[(0, &params_buf), (1, &rf), (2, &rows), (3, &phases), (4, &offsets), (5, &weights), (6, &analytic)]);
        let beamform_pass = pass("beamform", &[(0, &params_buf), (6, &analytic), (7, &elements), (8, &axes), (9, &voxels)]);
        gpu.check()?;
        Ok(GpuPlan {
            gpu,
            params,
            params_buf,
            rf,
            analytic,
            voxels,
            readback,
            analytic_pass,
            beamform_pass,
            frame_len: layout.frame_len,
            n_voxels,
            busy: Mutex::new(GpuTimings::default()),
        })
    }

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    /// The last frame's timings.
    pub fn timings(&self) -> GpuTimings {
        *self.busy.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Analytic `(re, im)` floats a host-made row set holds.
    pub(crate) fn analytic_len(&self) -> usize {
        2 * self.params.n_channels as usize * self.params.window_len as usize
    }

    /// Beamforms one frame into `out` (one value per voxel, or two for
    /// [`Mode::Complex`]), in the grid's order.
    pub(crate) fn beamform(&self, rows: Rows, mode: Mode, out: &mut [f32]) -> Result<(), BeamformError> {
        let per_voxel = if mode == Mode::Complex { 2 } else { 1 };
        if out.len() != self.n_voxels * per_voxel {
            return Err(BeamformError::OutputSize { got: out.len() / per_voxel, needed: self.n_voxels });
        }
        let mut timings = self.busy.lock().unwrap_or_else(|e| e.into_inner());
        self.gpu.check()?;
        let (device, queue) = (&self.gpu.device, &self.gpu.queue);
        let started = Instant::now();
        match rows {
            Rows::Frame(rf) => {
                if rf.len() != self.frame_len {
                    return Err(BeamformError::FrameLength { got: rf.len(), needed: self.frame_len });
                }
                // A copy is whole words: the odd last sample goes in a word of its own.
                let even = rf.len() & !1;
                queue.write_buffer(&self.rf, 0, bytemuck::cast_slice(&rf[..even]));
                if even < rf.len() {
                    queue.write_buffer(&self.rf, (even * 2) as u64, bytemuck::cast_slice(&[rf[even], 0]));
                }
            }
            Rows::Analytic(rows) => {
                if rows.len() != self.analytic_len() {
                    return Err(BeamformError::ScratchMismatch);
                }
                queue.write_buffer(&self.analytic, 0, bytemuck::cast_slice(rows));
            }
        }
        let analytic_invocations = self.params.n_channels as usize * self.params.window_len as usize;
        let (ax, ay) = groups(analytic_invocations);
        let (vx, vy) = groups(self.n_voxels);
        // One parameter block per pass (their dispatch widths differ).
        let block = |groups_x| Params { mode: mode as u32, groups_x, ..self.params };
        let run_analytic = matches!(rows, Rows::Frame(_));
        if run_analytic {
            queue.write_buffer(&self.params_buf, 0, bytemuck::bytes_of(&block(ax)));
        }
        queue.submit([]);
        self.gpu.wait()?;
        let uploaded = Instant::now();

        if run_analytic {
            let mut encoder = device.create_command_encoder(&Default::default());
            dispatch(&mut encoder, &self.analytic_pass, ax, ay);
            queue.submit([encoder.finish()]);
        }
        queue.write_buffer(&self.params_buf, 0, bytemuck::bytes_of(&block(vx)));
        let mut encoder = device.create_command_encoder(&Default::default());
        dispatch(&mut encoder, &self.beamform_pass, vx, vy);
        let bytes = (out.len() * 4) as u64;
        encoder.copy_buffer_to_buffer(&self.voxels, 0, &self.readback, 0, bytes);
        queue.submit([encoder.finish()]);
        self.gpu.wait()?;
        let computed = Instant::now();

        let slice = self.readback.slice(..bytes);
        let mapped: Arc<Mutex<Option<Result<(), wgpu::BufferAsyncError>>>> = Arc::default();
        {
            let mapped = mapped.clone();
            slice.map_async(wgpu::MapMode::Read, move |r| *mapped.lock().unwrap_or_else(|e| e.into_inner()) = Some(r));
        }
        self.gpu.wait()?;
        match mapped.lock().unwrap_or_else(|e| e.into_inner()).take() {
            Some(Ok(())) => {}
            Some(Err(e)) => return Err(BeamformError::Gpu(format!("reading the volume back: {e}"))),
            None => return Err(BeamformError::Gpu("reading the volume back: the device never answered".into())),
        }
        {
            let view = slice.get_mapped_range().map_err(|e| BeamformError::Gpu(format!("reading the volume back: {e}")))?;
            out.copy_from_slice(bytemuck::cast_slice(&view));
        }
        self.readback.unmap();
        let read = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        *timings = GpuTimings { upload_ms: ms(started, uploaded), kernel_ms: ms(uploaded, computed), readback_ms: ms(computed, read) };
        self.gpu.check()
    }
}

fn dispatch(encoder: &mut wgpu::CommandEncoder, (pipeline, group): &(wgpu::ComputePipeline, wgpu::BindGroup), x: u32, y: u32) {
    let mut pass = encoder.begin_compute_pass(&Default::default());
    pass.set_pipeline(pipeline);
    pass.set_bind_group(0, group, &[]);
    pass.dispatch_workgroups(x, y, 1);
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_buffer_over_the_devices_limit_is_refused_with_the_limit() {
        let limits = wgpu::Limits { max_storage_buffer_binding_size: 128 << 20, max_buffer_size: 256 << 20, ..Default::default() };
        assert!(super::fits(&[("the frame", 1 << 20), ("the volume", 128 << 20)], &limits).is_ok());
        let e = super::fits(&[("the frame", 1 << 20), ("the volume", (128 << 20) + 1)], &limits).unwrap_err().to_string();
        assert!(e.contains("the volume take 129 MiB") && e.contains("128 MiB a buffer"), "{e}");
        let small_allocation = wgpu::Limits { max_buffer_size: 64 << 20, ..limits };
        let e = super::fits(&[("the channels' analytic rows", 100 << 20)], &small_allocation).unwrap_err().to_string();
        assert!(e.contains("64 MiB"), "{e}");
    }
}
