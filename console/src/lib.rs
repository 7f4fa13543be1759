//! The operator's console: a stage beside the loop that shows the run as
//! it runs, in a browser and in 3D Slicer, and never is on the loop's path.
//!
//! - [`live`]: what is known of the run now (filled by the subscribers).
//! - [`mip`]: the tracking volume's three projections, as drawn.
//! - [`access`]: the token, the Origin and Host checks.
//! - [`http`]: the page and its API (tiny_http).
//! - [`igtl_server`]: OpenIGTLink clients (3D Slicer's OpenIGTLinkIF).
//! - [`slicer`]: the messages sent to them: the tracking volume in place,
//!   the probe's transform, the arm's state.

pub mod access;
pub mod http;
pub mod igtl_server;
pub mod live;
pub mod mip;
pub mod slicer;
