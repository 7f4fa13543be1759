//! Who may read the console's data and press its buttons.
//!
//! Every data request and every action carries the run's token
//! (`Authorization: Bearer <token>`, 128 random bits or more); without it,
//! 401. A request whose `Origin` is not the console's own, or whose `Host`
//! is not the console's address, is refused with 403 whatever its token:
//! another page open in the same browser must not read the images or press
//! E-STOP, even by DNS rebinding. Actions are POST only (405 otherwise).
//! The page's shell (HTML, script, styles) needs no token and holds no data.

use std::io::Read;

/// What a route needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    /// The page and its script: anyone on the host.
    Shell,
    /// State and live data: GET with the token.
    Data,
    /// E-STOP, Stop run: POST with the token.
    Action,
}

/// Why a request is refused: the status and a line saying what to do.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    pub status: u16,
    pub why: String,
}

/// The requests an attacker controls, reduced to what the checks read.
pub struct Request<'a> {
    pub method: &'a str,
    pub host: Option<&'a str>,
    pub origin: Option<&'a str>,
    pub authorization: Option<&'a str>,
}

#[derive(Debug, Clone)]
pub struct Access {
    token: String,
    /// The console's own `host:port`s (`127.0.0.1:PORT`, `localhost:PORT`);
    /// `None` when it listens beyond loopback, where any Host may reach it
    /// and the Origin must then be the Host's own.
    hosts: Option<Vec<String>>,
}

impl Access {
    pub fn new(token: String, hosts: Option<Vec<String>>) -> Access {
        Access { token, hosts }
    }

    pub fn token(&self) -> &str {
        &self.token
    }

    pub fn check(&self, route: Route, r: &Request) -> Result<(), Refusal> {
        let refuse = |status, why: &str| Err(Refusal { status, why: why.to_string() });
        let Some(host) = r.host else { return refuse(403, "no Host header: open the URL the supervisor printed") };
        let own_host = |h: &str| self.hosts.as_ref().is_none_or(|hosts| hosts.iter().any(|own| own.eq_ignore_ascii_case(h)));
        if !own_host(host) {
            return refuse(403, "the Host header is not the console's address: open the URL the supervisor printed");
        }
        if let Some(origin) = r.origin {
            let own = origin.strip_prefix("http://").is_some_and(|h| h.eq_ignore_ascii_case(host) && own_host(h));
            if !own {
                return refuse(403, "a request from another page's origin: only the console's own page may read it or act");
            }
        }
        match route {
            Route::Shell => return if r.method == "GET" || r.method == "HEAD" { Ok(()) } else { refuse(405, "use GET") },
            Route::Data if r.method != "GET" => return refuse(405, "use GET"),
            Route::Action if r.method != "POST" => return refuse(405, "actions are POST only"),
            _ => {}
        }
        let given = r.authorization.and_then(|a| a.strip_prefix("Bearer ")).map(str::trim);
        match given {
            Some(t) if same(t.as_bytes(), self.token.as_bytes()) => Ok(()),
            Some(_) => refuse(401, "wrong token: use the token in this run's console.json"),
            None => refuse(401, "no token: send Authorization: Bearer <token> (the token is in this run's console.json and in the URL the supervisor printed)"),
        }
    }
}

/// Equal bytes, compared in a time that does not depend on where they
/// differ.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// A new token: `bytes` random bytes from the kernel, as hex.
pub fn new_token(bytes: usize) -> std::io::Result<String> {
    let mut raw = vec![0u8; bytes];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut raw)?;
    Ok(raw.iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn access() -> Access {
        Access::new("00112233445566778899aabbccddeeff".into(), Some(vec!["127.0.0.1:8100".into(), "localhost:8100".into()]))
    }

    fn get<'a>(authorization: Option<&'a str>, origin: Option<&'a str>) -> Request<'a> {
        Request { method: "GET", host: Some("127.0.0.1:8100"), origin, authorization }
    }

    const GOOD: Option<&str> = Some("Bearer 00112233445566778899aabbccddeeff");

    #[test]
    fn data_needs_the_token() {
        let a = access();
        assert_eq!(a.check(Route::Data, &get(GOOD, None)), Ok(()));
        assert_eq!(a.check(Route::Data, &get(None, None)).unwrap_err().status, 401);
        assert_eq!(a.check(Route::Data, &get(Some("Bearer 00112233445566778899aabbccddeefe"), None)).unwrap_err().status, 401);
        assert_eq!(a.check(Route::Data, &get(Some("00112233445566778899aabbccddeeff"), None)).unwrap_err().status, 401, "the scheme is part of it");
        assert_eq!(a.check(Route::Shell, &get(None, None)), Ok(()), "the shell holds no data");
    }

    #[test]
    fn a_foreign_origin_is_refused_even_with_the_token() {
        let a = access();
        assert_eq!(a.check(Route::Data, &get(GOOD, Some("http://127.0.0.1:8100"))), Ok(()));
        let from_localhost = Request { host: Some("localhost:8100"), ..get(GOOD, Some("http://localhost:8100")) };
        assert_eq!(a.check(Route::Data, &from_localhost), Ok(()));
        assert_eq!(a.check(Route::Data, &get(GOOD, Some("http://localhost:8100"))).unwrap_err().status, 403, "an origin other than the host asked");
        for foreign in ["http://evil.example", "http://127.0.0.1:8101", "null", "https://127.0.0.1:8100"] {
            assert_eq!(a.check(Route::Action, &Request { method: "POST", origin: Some(foreign), ..get(GOOD, None) }).unwrap_err().status, 403, "{foreign}");
        }
    }

    #[test]
    fn a_foreign_host_is_refused_so_dns_rebinding_cannot_reach_the_data() {
        let a = access();
        let r = Request { host: Some("attacker.example:8100"), ..get(GOOD, None) };
        assert_eq!(a.check(Route::Data, &r).unwrap_err().status, 403);
        assert_eq!(a.check(Route::Shell, &Request { host: None, ..get(None, None) }).unwrap_err().status, 403);
    }

    #[test]
    fn beyond_loopback_any_host_may_ask_but_the_origin_must_be_its_own() {
        let a = Access::new("00112233445566778899aabbccddeeff".into(), None);
        let r = Request { host: Some("10.0.0.7:8100"), ..get(GOOD, Some("http://10.0.0.7:8100")) };
        assert_eq!(a.check(Route::Data, &r), Ok(()));
        let r = Request { host: Some("10.0.0.7:8100"), ..get(GOOD, Some("http://evil.example")) };
        assert_eq!(a.check(Route::Data, &r).unwrap_err().status, 403);
        assert_eq!(a.check(Route::Data, &Request { host: Some("10.0.0.7:8100"), ..get(None, None) }).unwrap_err().status, 401);
    }

    #[test]
    fn actions_are_post_only() {
        let a = access();
        assert_eq!(a.check(Route::Action, &get(GOOD, None)).unwrap_err().status, 405);
        assert_eq!(a.check(Route::Action, &Request { method: "POST", ..get(GOOD, None) }), Ok(()));
        assert_eq!(a.check(Route::Action, &Request { method: "POST", ..get(None, None) }).unwrap_err().status, 401);
    }

    #[test]
    fn a_token_has_the_bits_asked_for_and_differs_each_time() {
        let (a, b) = (new_token(16).unwrap(), new_token(16).unwrap());
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, b);
    }
}
