//! The supervisor's own connection to the arm's controller: the e-stop
//! channel, separate from the robot stage's motion connection.
//!
//! Through it the supervisor brings the arm up, centres the safe workspace on
//! the arm's pose at the start of the acquisition and loads level 2 (the safe
//! space and the motion limits) into the controller before the robot stage
//! starts; later it sends the e-stop (level 3), a controlled stop, or the
//! power cut (level 4). Every request has a short reply timeout: a
//! controller that does not answer an e-stop in time has its power cut.

use robot::driver::{ArmClient, DriverError};
use robot::protocol::Request;
use robot::trajectory::MotionLimits;
use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};
use wire::SafeWorkspace;
use wire::config::Pipeline;

/// How long an e-stop or a stop may take to be answered.
pub const SAFETY_REPLY_TIMEOUT: Duration = Duration::from_millis(20);

pub struct ArmLink {
    client: ArmClient,
}

#[derive(Debug, thiserror::Error)]
pub enum ArmLinkError {
    #[error("{0} did not appear: robot-sim did not say where it listens")]
    NoAddress(String),
    #[error("robot.address = {0:?}: {1}")]
    BadAddress(String, String),
    #[error(transparent)]
    Driver(#[from] DriverError),
    #[error("writing {0}: {1}")]
    Write(String, std::io::Error),
}

/// The controller's address: the configured one, or the one the simulator
/// wrote in the run folder.
fn address(cfg: &Pipeline, run_dir: &Path, wait: Duration) -> Result<SocketAddr, ArmLinkError> {
    let addr: SocketAddr =
        cfg.robot.address.parse().map_err(|e: std::net::AddrParseError| ArmLinkError::BadAddress(cfg.robot.address.clone(), e.to_string()))?;
    if addr.port() != 0 {
        return Ok(addr);
    }
    let file = run_dir.join("robot-sim.addr");
    let until = Instant::now() + wait;
    loop {
        if let Some(a) = std::fs::read_to_string(&file).ok().and_then(|t| t.trim().parse().ok()) {
            return Ok(a);
        }
        if Instant::now() > until {
            return Err(ArmLinkError::NoAddress(file.display().to_string()));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

impl ArmLink {
    pub fn connect(cfg: &Pipeline, run_dir: &Path) -> Result<ArmLink, ArmLinkError> {
        let wait = Duration::from_secs_f64(cfg.robot.connect_timeout_s);
        let addr = address(cfg, run_dir, wait)?;
        let client = ArmClient::connect_within(addr, Duration::from_millis(500), wait)?;
        Ok(ArmLink { client })
    }

    /// Power-off to standby, the workspace centred on the arm's pose now,
    /// level 2 loaded; writes `workspace.json` for the robot stage.
    pub fn prepare(&mut self, cfg: &Pipeline, run_dir: &Path) -> Result<SafeWorkspace, ArmLinkError> {
        self.client.bring_up()?;
        let start = self.client.read_pose()?;
        let workspace = SafeWorkspace::from_config(&cfg.safety, start.position);
        self.client.set_safe_space(workspace.into())?;
        self.client.set_motion_limits(MotionLimits { max_speed_mm_s: cfg.safety.max_speed_mm_s, max_accel_mm_s2: cfg.safety.max_accel_mm_s2 })?;
        workspace.write(run_dir).map_err(|e| ArmLinkError::Write(wire::run::WORKSPACE_FILE.into(), e))?;
        self.client.set_timeout(SAFETY_REPLY_TIMEOUT)?;
        Ok(workspace)
    }

    /// Level 3.
    pub fn estop(&mut self) -> Result<(), DriverError> {
        self.client.emergency_stop()
    }

    /// After an e-stop, once a person says so: releases the e-stop input
    /// and brings the arm back to standby, its safe space and limits as
    /// they were. Refused by the controller while the arm still moves.
    pub fn reset_estop(&mut self) -> Result<(), DriverError> {
        self.client.release_emergency_stop()?;
        self.client.request(&Request::StartMaster)?;
        self.client.request(&Request::GrpPowerOn).map(|_| ())
    }

    /// A controlled stop (a stage is missing and its policy says stop).
    pub fn controlled_stop(&mut self) -> Result<(), DriverError> {
        self.client.stop()
    }

    /// Level 4, the controller's side: every motor off at once, the pose held
    /// on the brakes. The caller then ends the controller process.
    pub fn power_cut(&mut self) -> Result<(), DriverError> {
        self.client.request(&Request::PowerCut).map(|_| ())
    }
}
