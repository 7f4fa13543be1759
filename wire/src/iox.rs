//! Opening tandem's iceoryx2 services the same way in every process.
//!
//! The creator of a service fixes its limits and an opener asking for more
//! fails, so every process opens each stream through the one function here.
//! Every run has its own prefix and root folder: runs and parallel tests never
//! see each other, and the supervisor can remove exactly what a run left.

use crate::messages::{Heartbeat, MotionEstimate, RfHeader, RobotCommand, RobotTelemetry, VolumeHeader};
use crate::services;
use iceoryx2::config::Config;
use iceoryx2::node::{NodeState, NodeView, NodeWaitFailure};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use iceoryx2::waitset::{WaitSetRunError, WaitSetRunResult};
use std::path::{Path as StdPath, PathBuf};

pub type Node = iceoryx2::node::Node<ipc::Service>;
pub type PubSub<P, H = ()> = publish_subscribe::PortFactory<ipc::Service, P, H>;
pub type Event = event::PortFactory<ipc::Service>;

/// Errors opening the shared-memory transport.
#[derive(Debug, thiserror::Error)]
pub enum IoxError {
    #[error("iceoryx2 prefix {0:?} is not a valid file name prefix (letters, digits, '_', '-', '.')")]
    BadPrefix(String),
    #[error("iceoryx2 root folder {0:?} is not a valid absolute path")]
    BadRoot(PathBuf),
    #[error("cannot create the iceoryx2 node {name:?}: {detail}")]
    Node { name: String, detail: String },
    #[error("cannot open service {service:?}: {detail}")]
    Service { service: &'static str, detail: String },
}

/// Where a run's shared memory lives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Transport {
    /// File-name prefix of everything the run puts in /dev/shm.
    pub prefix: String,
    /// Folder for iceoryx2's node and service records.
    pub root: PathBuf,
}

impl Transport {
    pub fn config(&self) -> Result<Config, IoxError> {
        let mut cfg = Config::default();
        cfg.global.prefix = FileName::new(self.prefix.as_bytes()).map_err(|_| IoxError::BadPrefix(self.prefix.clone()))?;
        let mut root = self.root.to_string_lossy().into_owned();
        if !root.ends_with('/') {
            root.push('/');
        }
        let path = Path::new(root.as_bytes()).map_err(|_| IoxError::BadRoot(self.root.clone()))?;
        cfg.global.set_root_path(&path);
        Ok(cfg)
    }

    /// Creates this process's node, named after its stage.
    pub fn node(&self, name: &str) -> Result<Node, IoxError> {
        let cfg = self.config()?;
        let node_name = NodeName::new(name).map_err(|e| IoxError::Node { name: name.into(), detail: format!("{e:?}") })?;
        NodeBuilder::new().name(&node_name).config(&cfg).create::<ipc::Service>().map_err(|e| IoxError::Node { name: name.into(), detail: format!("{e:?}") })
    }

    /// Removes the resources of this run's nodes whose processes died
    /// without cleaning up (a SIGKILL): returns the names of the nodes
    /// removed. Safe while other processes of the run are alive.
    pub fn remove_dead_nodes(&self) -> Result<Vec<String>, IoxError> {
        let cfg = self.config()?;
        let mut dead = Vec::new();
        let mut removed = Vec::new();
        Node::list(&cfg, |state| {
            if let NodeState::Dead(view) = state {
                dead.push(view);
            }
            CallbackProgression::Continue
        })
        .map_err(|e| IoxError::Node { name: "(listing)".into(), detail: format!("{e:?}") })?;
        for view in dead {
            let name = view.details().as_ref().map_or("(unnamed)".to_string(), |d| d.name().as_str().to_string());
            if view.try_remove_stale_resources().is_ok() {
                removed.push(name);
            }
        }
        Ok(removed)
    }

    /// How many of this run's nodes are alive (0 when listing fails).
    pub fn alive_nodes(&self) -> usize {
        let Ok(cfg) = self.config() else { return 0 };
        let mut alive = 0;
        let _ = Node::list(&cfg, |state| {
            if matches!(state, NodeState::Alive(_)) {
                alive += 1;
            }
            CallbackProgression::Continue
        });
        alive
    }

    /// Removes what the run left in /dev/shm and its root folder. Call only
    /// when every process of the run has ended.
    pub fn remove_leftovers(&self) -> std::io::Result<usize> {
        let mut removed = 0;
        if let Ok(dir) = std::fs::read_dir("/dev/shm") {
            for entry in dir.flatten() {
                if entry.file_name().to_string_lossy().starts_with(&self.prefix) {
                    let _ = std::fs::remove_file(entry.path());
                    removed += 1;
                }
            }
        }
        if self.root.exists() {
            std::fs::remove_dir_all(&self.root)?;
        }
        Ok(removed)
    }

    /// Files of this run still in /dev/shm.
    pub fn leftovers(&self) -> Vec<PathBuf> {
        std::fs::read_dir("/dev/shm")
            .map(|d| d.flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&self.prefix)).map(|e| e.path()).collect())
            .unwrap_or_default()
    }

    /// A transport unique to this process and moment, under `base`. Names
    /// are kept short: iceoryx2 puts the prefix, the root and a 40-character
    /// service hash into Unix socket paths, which may not exceed 108 bytes.
    pub fn unique(tag: &str, base: &StdPath) -> Transport {
        let nonce = (crate::clock::now_ns() / 1000) & 0xff_ffff;
        let prefix = format!("{tag}{:x}{nonce:06x}_", std::process::id());
        let root = base.join(&prefix);
        Transport { prefix, root }
    }
}

/// Drains a subscriber through `receive`, keeping only the newest sample
/// (consumers act on the latest frame, never on a backlog) and counting the
/// ones it overtook.
pub fn newest<S, E>(mut receive: impl FnMut() -> Result<Option<S>, E>, overtaken: &mut u64) -> Result<Option<S>, E> {
    let mut newest = None;
    while let Some(s) = receive()? {
        if newest.is_some() {
            *overtaken += 1;
        }
        newest = Some(s);
    }
    Ok(newest)
}

fn service_name(name: &'static str) -> Result<ServiceName, IoxError> {
    ServiceName::new(name).map_err(|e| IoxError::Service { service: name, detail: format!("{e:?}") })
}

fn fail(service: &'static str) -> impl Fn(String) -> IoxError {
    move |detail| IoxError::Service { service, detail }
}

/// The RF frame stream. Slow consumers never slow the producer (safe overflow).
pub fn rf_service(node: &Node) -> Result<PubSub<[i16], RfHeader>, IoxError> {
    node.service_builder(&service_name(services::RF)?)
        .publish_subscribe::<[i16]>()
        .user_header::<RfHeader>()
        .max_publishers(services::MAX_PUBLISHERS)
        .max_subscribers(4)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| fail(services::RF)(format!("{e:?}")))
}

/// The sequence descriptor, kept in history for late subscribers.
pub fn sequence_service(node: &Node) -> Result<PubSub<[u8]>, IoxError> {
    node.service_builder(&service_name(services::SEQUENCE)?)
        .publish_subscribe::<[u8]>()
        .max_publishers(services::MAX_PUBLISHERS)
        .max_subscribers(services::MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(1)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| fail(services::SEQUENCE)(format!("{e:?}")))
}

/// Beamformed volumes.
pub fn volume_service(node: &Node) -> Result<PubSub<[f32], VolumeHeader>, IoxError> {
    node.service_builder(&service_name(services::VOLUME)?)
        .publish_subscribe::<[f32]>()
        .user_header::<VolumeHeader>()
        .max_publishers(services::MAX_PUBLISHERS)
        .max_subscribers(services::MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(4)
        .subscriber_max_borrowed_samples(2)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| fail(services::VOLUME)(format!("{e:?}")))
}

fn fixed_service<T>(node: &Node, name: &'static str, buffer: usize) -> Result<PubSub<T>, IoxError>
where
    T: std::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .max_publishers(services::MAX_PUBLISHERS)
        .max_subscribers(services::MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(buffer)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| fail(name)(format!("{e:?}")))
}

pub fn health_service(node: &Node) -> Result<PubSub<Heartbeat>, IoxError> {
    node.service_builder(&service_name(services::HEALTH)?)
        .publish_subscribe::<Heartbeat>()
        .max_publishers(services::MAX_HEARTBEATS)
        .max_subscribers(2)
        .subscriber_max_buffer_size(64)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| fail(services::HEALTH)(format!("{e:?}")))
}

pub fn motion_service(node: &Node) -> Result<PubSub<MotionEstimate>, IoxError> {
    fixed_service(node, services::MOTION, 16)
}

pub fn robot_command_service(node: &Node) -> Result<PubSub<RobotCommand>, IoxError> {
    fixed_service(node, services::ROBOT_COMMAND, 16)
}

pub fn telemetry_service(node: &Node) -> Result<PubSub<RobotTelemetry>, IoxError> {
    // The supervisor checks every sample: room for its 5 ms poll and more.
    fixed_service(node, services::TELEMETRY, 32)
}

/// The event service paired with a stream, for waking its consumers.
pub fn wakeup(node: &Node, name: &'static str) -> Result<Event, IoxError> {
    node.service_builder(&service_name(name)?).event().open_or_create().map_err(|e| fail(name)(format!("{e:?}")))
}

/// Runs a stage's WaitSet until its callback stops it or the process is
/// asked to end (SIGTERM, SIGINT). iceoryx2 reports every interrupted wait
/// as `Interrupt`, and a process stopped and continued (SIGSTOP, SIGCONT:
/// a debugger, a job-control pause, the supervisor's own fault tests) has
/// its wait interrupted with no such request: that one is waited again, or
/// a paused stage would end as if told to.
pub fn run_waitset<F: FnMut(WaitSetAttachmentId<ipc::Service>) -> CallbackProgression>(
    waitset: &WaitSet<ipc::Service>,
    mut on_event: F,
) -> Result<WaitSetRunResult, WaitSetRunError> {
    loop {
        match waitset.wait_and_process(&mut on_event)? {
            WaitSetRunResult::Interrupt if !termination_requested() => continue,
            done => return Ok(done),
        }
    }
}

/// Whether this process has been asked to end (SIGTERM, SIGINT), as a
/// stage's loop checks between frames; a wait interrupted by anything else
/// (SIGCONT after a pause) is not a request.
pub fn asked_to_stop(node: &Node) -> bool {
    match node.wait(std::time::Duration::ZERO) {
        Ok(()) => false,
        Err(NodeWaitFailure::Interrupt) => termination_requested(),
        Err(_) => true,
    }
}

fn termination_requested() -> bool {
    iceoryx2_bb_posix::signal::SignalHandler::termination_requested()
}
