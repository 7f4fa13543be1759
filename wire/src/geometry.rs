//! Points, poses and voxel grids, with their frame in the type.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};
use std::ops::{Add, Mul, Sub};

/// A point or vector in the world (lab) frame, the arm's base frame, in mm.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
pub struct WorldMm(pub [f64; 3]);

/// A point or vector in the probe frame in mm: x lateral, y elevational,
/// z depth (positive into the tissue), origin at the centre of the aperture.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
pub struct ProbeMm(pub [f64; 3]);

macro_rules! vector_ops {
    ($t:ident) => {
        impl $t {
            pub const ZERO: $t = $t([0.0; 3]);

            pub fn norm(self) -> f64 {
                self.dot(self).sqrt()
            }

            pub fn dot(self, o: $t) -> f64 {
                self.0[0] * o.0[0] + self.0[1] * o.0[1] + self.0[2] * o.0[2]
            }

            pub fn is_finite(self) -> bool {
                self.0.iter().all(|v| v.is_finite())
            }
        }
        impl Add for $t {
            type Output = $t;
            fn add(self, o: $t) -> $t {
                $t([self.0[0] + o.0[0], self.0[1] + o.0[1], self.0[2] + o.0[2]])
            }
        }
        impl Sub for $t {
            type Output = $t;
            fn sub(self, o: $t) -> $t {
                $t([self.0[0] - o.0[0], self.0[1] - o.0[1], self.0[2] - o.0[2]])
            }
        }
        impl Mul<f64> for $t {
            type Output = $t;
            fn mul(self, k: f64) -> $t {
                $t([self.0[0] * k, self.0[1] * k, self.0[2] * k])
            }
        }
    };
}
vector_ops!(WorldMm);
vector_ops!(ProbeMm);

/// The safe workspace: a box of half-extents `half_mm` (x lateral, y
/// elevational, z depth; world axes are parallel to the probe's) around
/// `centre`, the arm's position when the acquisition started. Level 1 (the
/// robot stage) and level 2 (the controller) keep the arm inside it; the
/// supervisor writes it to the run folder (`workspace.json`), which a
/// restarted robot stage reads, so the box never moves with the arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SafeWorkspace {
    #[serde(rename = "centre_mm")]
    pub centre: WorldMm,
    pub half_mm: [f64; 3],
}

impl SafeWorkspace {
    /// The pipeline's `[safety]` box around `centre`.
    pub fn from_config(safety: &crate::config::Safety, centre: WorldMm) -> SafeWorkspace {
        SafeWorkspace { centre, half_mm: safety.workspace_half_mm }
    }

    /// Inside or on the faces; a non-finite point never is.
    pub fn contains(&self, p: WorldMm) -> bool {
        p.is_finite() && (0..3).all(|a| (p.0[a] - self.centre.0[a]).abs() <= self.half_mm[a])
    }

    /// How far `p` lies outside, mm (0 inside or on a face).
    pub fn outside_mm(&self, p: WorldMm) -> f64 {
        (0..3).map(|a| ((p.0[a] - self.centre.0[a]).abs() - self.half_mm[a]).max(0.0)).fold(0.0f64, |m, d| m.hypot(d))
    }
}

/// The probe's pose in the world frame: where the aperture centre is, and the
/// arm's reported tool rotation (Rx, Ry, Rz in degrees, as the controller
/// reports it). The probe axes are parallel to the world axes when the
/// rotation is the start rotation, which the 3-DoF loop never changes.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
pub struct Pose {
    pub position: WorldMm,
    pub rotation_deg: [f64; 3],
}

impl Pose {
    pub fn at(position: WorldMm) -> Pose {
        Pose { position, rotation_deg: [0.0; 3] }
    }

    /// A world point seen from this probe pose.
    pub fn to_probe(&self, p: WorldMm) -> ProbeMm {
        ProbeMm((p - self.position).0)
    }

    /// A probe-frame point placed in the world.
    pub fn to_world(&self, p: ProbeMm) -> WorldMm {
        self.position + WorldMm(p.0)
    }

    /// A probe-frame displacement expressed in the world frame (axes parallel).
    pub fn displacement_to_world(&self, d: ProbeMm) -> WorldMm {
        WorldMm(d.0)
    }
}

/// A regular voxel grid in the probe frame. Voxel `(ix, iy, iz)` is centred at
/// `origin_mm + (ix, iy, iz) * spacing_mm`; data are stored with z fastest
/// (index `(ix * ny + iy) * nz + iz`), which is C order for a NumPy array of
/// shape `(nx, ny, nz)`.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
pub struct Grid {
    pub origin_mm: ProbeMm,
    pub spacing_mm: [f64; 3],
    pub dims: [u32; 3],
    pub _reserved: u32,
}

impl Grid {
    /// A grid of `dims` voxels of `spacing_mm` centred on `centre`.
    pub fn centred(centre: ProbeMm, spacing_mm: [f64; 3], dims: [u32; 3]) -> Grid {
        let mut origin = [0.0; 3];
        for a in 0..3 {
            origin[a] = centre.0[a] - 0.5 * (dims[a] as f64 - 1.0) * spacing_mm[a];
        }
        Grid { origin_mm: ProbeMm(origin), spacing_mm, dims, _reserved: 0 }
    }

    /// A grid spanning `[min, max]` (inclusive of both ends where the spacing allows).
    pub fn spanning(min: ProbeMm, max: ProbeMm, spacing_mm: f64) -> Grid {
        let mut dims = [0u32; 3];
        for a in 0..3 {
            dims[a] = (((max.0[a] - min.0[a]) / spacing_mm).floor() as u32 + 1).max(1);
        }
        Grid { origin_mm: min, spacing_mm: [spacing_mm; 3], dims, _reserved: 0 }
    }

    pub fn len(&self) -> usize {
        self.dims.iter().map(|&d| d as usize).product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn dims_usize(&self) -> [usize; 3] {
        [self.dims[0] as usize, self.dims[1] as usize, self.dims[2] as usize]
    }

    pub fn index(&self, ix: usize, iy: usize, iz: usize) -> usize {
        (ix * self.dims[1] as usize + iy) * self.dims[2] as usize + iz
    }

    /// Centre of voxel `(ix, iy, iz)`.
    pub fn position(&self, ix: usize, iy: usize, iz: usize) -> ProbeMm {
        let i = [ix as f64, iy as f64, iz as f64];
        let mut p = [0.0; 3];
        for a in 0..3 {
            p[a] = self.origin_mm.0[a] + i[a] * self.spacing_mm[a];
        }
        ProbeMm(p)
    }

    /// The centre of the grid.
    pub fn centre(&self) -> ProbeMm {
        let mut p = [0.0; 3];
        for a in 0..3 {
            p[a] = self.origin_mm.0[a] + 0.5 * (self.dims[a] as f64 - 1.0) * self.spacing_mm[a];
        }
        ProbeMm(p)
    }

    /// Whether a ball of `radius_mm` at `p` lies wholly inside the imaged box
    /// (the box reaches half a voxel beyond the outer voxel centres).
    pub fn contains_ball(&self, p: ProbeMm, radius_mm: f64) -> bool {
        (0..3).all(|a| {
            let lo = self.origin_mm.0[a] - 0.5 * self.spacing_mm[a];
            let hi = lo + self.dims[a] as f64 * self.spacing_mm[a];
            p.0[a] - radius_mm >= lo && p.0[a] + radius_mm <= hi
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centred_grid_is_centred_and_indexed_z_fastest() {
        let g = Grid::centred(ProbeMm([1.0, -2.0, 25.0]), [0.4; 3], [31, 31, 31]);
        let c = g.centre();
        for a in 0..3 {
            assert!((c.0[a] - [1.0, -2.0, 25.0][a]).abs() < 1e-12);
        }
        assert_eq!(g.index(0, 0, 1), 1);
        assert_eq!(g.index(0, 1, 0), 31);
        assert_eq!(g.index(1, 0, 0), 31 * 31);
        assert!(g.contains_ball(c, 0.5));
        assert!(!g.contains_ball(ProbeMm([1.0 + 6.0, -2.0, 25.0]), 0.5));
    }

    #[test]
    fn pose_round_trips_points() {
        let pose = Pose::at(WorldMm([10.0, 5.0, -3.0]));
        let w = WorldMm([11.0, 4.0, 22.0]);
        assert_eq!(pose.to_world(pose.to_probe(w)), w);
    }
}
