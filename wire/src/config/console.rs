//! `[console]`: the operator's console, a page in a browser and an
//! OpenIGTLink server for 3D Slicer, watching the run from beside the loop.

use super::Checker;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Console {
    /// Start the console stage. It is never on the loop's path: its
    /// failure or absence changes nothing for acquisition, tracking or
    /// safety. Default true.
    pub enabled: bool,
    /// The address both servers listen on. Anything but a loopback address
    /// lets other machines reach the page and the images (they still need
    /// the run's token), and the supervisor says so at the start. Default
    /// "127.0.0.1".
    pub listen: String,
    /// The page's port; 0: any free port (the URL is printed and in the
    /// run folder's console.json). Default 0.
    pub http_port: u16,
    /// The OpenIGTLink server's port (3D Slicer: OpenIGTLinkIF, client,
    /// this port); 0: any free port (in console.json). Default 18944, the
    /// protocol's own; when another run has it, the console takes a free
    /// port and says so.
    pub igtl_port: u16,
    /// Updates a second the page asks for (projections, numbers, events).
    /// Default 20.
    pub update_hz: f64,
    /// Volumes a second sent to OpenIGTLink clients, with the probe's
    /// transform. Default 10.
    pub igtl_hz: f64,
}

impl Default for Console {
    fn default() -> Self {
        Console { enabled: true, listen: "127.0.0.1".into(), http_port: 0, igtl_port: 18944, update_hz: 20.0, igtl_hz: 10.0 }
    }
}

impl Console {
    /// The listen address parsed, and whether it is a loopback one.
    pub fn listen_address(&self) -> Result<std::net::IpAddr, String> {
        self.listen.parse().map_err(|e| format!("{e}"))
    }

    pub(super) fn check(&self, c: &mut Checker) {
        if self.listen_address().is_err() {
            c.fail("console.listen", "an IP address (\"127.0.0.1\", or \"0.0.0.0\" for every interface)", format!("{:?}", self.listen));
        }
        c.range("console.update_hz", self.update_hz, 0.0, 100.0, true, "updates a second");
        c.range("console.igtl_hz", self.igtl_hz, 0.0, 100.0, true, "volumes a second");
        if self.enabled && self.http_port != 0 && self.http_port == self.igtl_port {
            c.fail("console.igtl_port", "a port other than console.http_port", self.igtl_port);
        }
    }
}
