//! What 3D Slicer gets over OpenIGTLink, and in which frame.
//!
//! The frame is the arm's world frame (the stage's: x lateral, y
//! elevational, z depth, mm), sent as RAS with no flip: R is tandem's x, A
//! its y, S its z. So in Slicer the probe looks along +S and the picture
//! is upside down against anatomical habit, but every coordinate Slicer
//! shows is the one in tandem's files.
//!
//! - IMAGE `TrackingVolume`: the newest tracking volume, float32 (the
//!   beamformed magnitude, linear, as `beamform volume` writes it to
//!   NIfTI), i along x, j along y, k along z, placed in the world where the
//!   probe was when it was acquired: it moves with the probe.
//! - TRANSFORM `ProbeToWorld`: the probe's pose at that acquisition
//!   (the probe frame's axes stay parallel to the world's: a translation).
//! - STATUS `Arm`: the arm controller's state, sent when it changes and to
//!   each client as it connects.
//!
//! Every message's timestamp is the frame's acquisition time (Unix time).

use crate::live::Volume;
use igtl::{Coordinates, IgtlError, ImageGeometry, Pose, Status, Timestamp, status_code};
use wire::ControllerState;

pub const IMAGE_DEVICE: &str = "TrackingVolume";
pub const TRANSFORM_DEVICE: &str = "ProbeToWorld";
pub const STATUS_DEVICE: &str = "Arm";

/// The IMAGE and TRANSFORM of one volume.
pub fn volume_messages(v: &Volume, acquired: Timestamp) -> Result<[Vec<u8>; 2], IgtlError> {
    let [nx, ny, nz] = v.grid.dims_usize();
    let too_big = |n: usize| u16::try_from(n).map_err(|_| IgtlError::Malformed(format!("{n} voxels along an axis: IMAGE holds at most 65535")));
    let size = [too_big(nx)?, too_big(ny)?, too_big(nz)?];
    // tandem's volumes are z fastest; IMAGE is i (= x) fastest.
    let mut voxels = vec![0f32; v.data.len()];
    for x in 0..nx {
        for y in 0..ny {
            for z in 0..nz {
                voxels[x + nx * (y + ny * z)] = v.data[z + nz * (y + ny * x)];
            }
        }
    }
    let position = v.probe_pose.position.0;
    let origin = v.grid.origin_mm.0;
    let geometry = ImageGeometry {
        size,
        directions: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        spacing_mm: v.grid.spacing_mm,
        origin_mm: [position[0] + origin[0], position[1] + origin[1], position[2] + origin[2]],
        coordinates: Coordinates::Ras,
    };
    let image = igtl::message("IMAGE", IMAGE_DEVICE, acquired, &igtl::image_content(&geometry, &voxels)?)?;
    let transform = igtl::message("TRANSFORM", TRANSFORM_DEVICE, acquired, &igtl::transform_content(&Pose::translation(position)))?;
    Ok([image, transform])
}

/// STATUS for the arm's state.
pub fn arm_status(state: ControllerState, at: Timestamp) -> Result<Vec<u8>, IgtlError> {
    use ControllerState::*;
    let (code, message) = match state {
        Standby => (status_code::OK, "at standby: taking targets"),
        Moving => (status_code::OK, "moving to a target"),
        Stopping => (status_code::OK, "stopping"),
        Disabled => (status_code::DISABLED, "disabled: takes no targets"),
        Error => (status_code::UNKNOWN_ERROR, "in error: takes no targets"),
        OutOfSafeSpace => (status_code::PANIC, "stopped at the edge of its safe workspace"),
        EmergencyStop => (status_code::PANIC, "e-stop: braked to rest and latched; supervisor reset releases it"),
        PowerCut => (status_code::HARDWARE_FAILURE, "power cut: the arm holds on its brakes"),
    };
    let status = Status { code, subcode: state as i64, error_name: format!("{state:?}"), message: message.into() };
    igtl::message("STATUS", STATUS_DEVICE, at, &igtl::status_content(&status)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mip::projections;
    use wire::{Grid, ProbeMm, WorldMm};

    #[test]
    fn the_image_is_placed_where_the_probe_was_and_voxels_keep_their_positions() {
        let grid = Grid::centred(ProbeMm([1.0, 0.0, 40.0]), [0.3, 0.3, 0.4], [4, 3, 2]);
        let data: Vec<f32> = (0..24).map(|i| i as f32).collect();
        let v = Volume {
            frame: 1,
            t_acq_ns: 0,
            grid,
            probe_pose: wire::Pose::at(WorldMm([10.0, -5.0, 2.0])),
            projections: projections(&data, [4, 3, 2], grid.spacing_mm, 40.0),
            data: data.clone(),
        };
        let [image, transform] = volume_messages(&v, Timestamp::default()).unwrap();
        let image = igtl::read_message(&mut &image[..], 1 << 20).unwrap();
        let (g, voxels) = igtl::read_image(&image.content).unwrap();
        assert_eq!(g.size, [4, 3, 2]);
        let m = g.ijk_to_frame();
        for (x, y, z) in [(0, 0, 0), (3, 2, 1), (2, 1, 0)] {
            let world: Vec<f64> = (0..3).map(|r| m[r][0] * x as f64 + m[r][1] * y as f64 + m[r][2] * z as f64 + m[r][3]).collect();
            let expected = v.probe_pose.to_world(grid.position(x, y, z)).0;
            assert!((0..3).all(|a| (world[a] - expected[a]).abs() < 1e-4), "{world:?} vs {expected:?}");
            assert_eq!(voxels[x + 4 * (y + 3 * z)], data[grid.index(x, y, z)], "voxel ({x}, {y}, {z})");
        }
        let pose = igtl::read_transform(&igtl::read_message(&mut &transform[..], 1024).unwrap().content).unwrap();
        assert_eq!(pose.translation_mm, [10.0, -5.0, 2.0]);
    }

    #[test]
    fn an_estop_is_the_protocols_panic() {
        let m = arm_status(ControllerState::EmergencyStop, Timestamp::default()).unwrap();
        let s = igtl::read_status(&igtl::read_message(&mut &m[..], 1024).unwrap().content).unwrap();
        assert_eq!((s.code, s.error_name.as_str()), (status_code::PANIC, "EmergencyStop"));
        assert_eq!(s.subcode, ControllerState::EmergencyStop as i64);
    }
}
