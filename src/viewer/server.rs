//! The viewer's HTTP server: `std::net`, one thread per connection (a
//! viewer has one or two clients; the bound on connections keeps a flood
//! from spawning threads without end), routes from the [`Site`]
//! allow-list, and the page's reports.
//!
//! Bound to loopback (the default), it also refuses requests whose `Host`
//! is not a loopback name: a web page elsewhere that points a DNS name at
//! 127.0.0.1 (DNS rebinding) would otherwise read the served files.

use std::io::{Read, Write};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::error::{Error, Result};

use super::http::{self, HeadError, Method, Request};
use super::site::{Content, Site};

/// The port `omnisplat view` tries first when none is asked for.
pub const DEFAULT_PORT: u16 = 8080;
/// How many ports after the first one to try when none was asked for.
pub const PORT_TRIES: u16 = 20;
/// Connections served at once; more get 503.
pub const MAX_CONNECTIONS: usize = 64;
/// Reports kept (the oldest go first).
pub const MAX_REPORTS: usize = 256;
/// Longest `/api/wait` hold.
pub const WAIT_LIMIT: Duration = Duration::from_secs(30);
const READ_TIMEOUT: Duration = Duration::from_secs(10);
const WRITE_TIMEOUT: Duration = Duration::from_secs(60);
const REPORT_FIELD_CHARS: usize = 500;
/// The page's reports that end an `/api/wait`: something to see (the
/// first frame, or the message that there is no model to show) or an
/// error.
const WAIT_ENDS: [&str; 3] = ["first-frame", "no-model", "error"];

/// Which port to listen on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Port {
    /// This one or an error (0: any free one).
    Exact(u16),
    /// The first free one of this and the [`PORT_TRIES`] after it.
    FirstFreeFrom(u16),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServeOptions {
    pub host: IpAddr,
    pub port: Port,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            host: IpAddr::V4(Ipv4Addr::LOCALHOST),
            port: Port::FirstFreeFrom(DEFAULT_PORT),
        }
    }
}

/// The warning `--host` deserves: anyone who reaches the address can read
/// what is served. None for a loopback address.
pub fn host_warning(host: IpAddr) -> Option<String> {
    (!host.is_loopback()).then(|| {
        format!(
            "warning: serving on {host}, not only this machine: anyone who can reach it can view \
             the splat and the files it serves (drop --host to serve on 127.0.0.1 only)"
        )
    })
}

/// One thing the page said through `/api/report`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Report {
    pub session: String,
    pub event: String,
    pub detail: String,
}

struct Shared {
    site: Site,
    addr: SocketAddr,
    loopback: bool,
    stop: AtomicBool,
    connections: AtomicUsize,
    reports: Mutex<Vec<Report>>,
    reported: Condvar,
}

/// A running viewer; stops when dropped.
pub struct Server {
    shared: Arc<Shared>,
    accept: Option<JoinHandle<()>>,
}

impl Server {
    pub fn start(site: Site, opts: &ServeOptions) -> Result<Server> {
        let listener = bind(opts)?;
        let addr = listener.local_addr().map_err(|e| {
            Error::InvalidArgument(format!("cannot read the listening address: {e}"))
        })?;
        let shared = Arc::new(Shared {
            site,
            addr,
            loopback: opts.host.is_loopback(),
            stop: AtomicBool::new(false),
            connections: AtomicUsize::new(0),
            reports: Mutex::new(Vec::new()),
            reported: Condvar::new(),
        });
        let s = shared.clone();
        let accept = std::thread::Builder::new()
            .name("view-accept".into())
            .spawn(move || accept_loop(listener, s))
            .map_err(|e| Error::InvalidArgument(format!("cannot start the server thread: {e}")))?;
        tracing::info!(%addr, "viewer listening");
        Ok(Server {
            shared,
            accept: Some(accept),
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.shared.addr
    }

    /// The page's URL (a loopback name for a wildcard address).
    pub fn url(&self) -> String {
        let ip = match self.addr().ip() {
            IpAddr::V4(a) if a.is_unspecified() => IpAddr::V4(Ipv4Addr::LOCALHOST),
            IpAddr::V6(a) if a.is_unspecified() => IpAddr::V6(Ipv6Addr::LOCALHOST),
            ip => ip,
        };
        format!("http://{}/", SocketAddr::new(ip, self.addr().port()))
    }

    pub fn site(&self) -> &Site {
        &self.shared.site
    }

    /// Every report received so far (at most [`MAX_REPORTS`]).
    pub fn reports(&self) -> Vec<Report> {
        self.shared
            .reports
            .lock()
            .map(|r| r.clone())
            .unwrap_or_default()
    }

    /// Block until a report satisfies `pred` or `timeout` passes.
    pub fn wait_for_report(
        &self,
        timeout: Duration,
        pred: impl Fn(&Report) -> bool,
    ) -> Option<Report> {
        wait_report(&self.shared, timeout, pred)
    }

    /// Block until the server stops (never, for the command line: Ctrl-C).
    pub fn join(mut self) {
        if let Some(h) = self.accept.take() {
            let _ = h.join();
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.reported.notify_all();
        // Wake the blocking accept with a connection of our own.
        let wake = match self.shared.addr.ip() {
            IpAddr::V4(a) if a.is_unspecified() => IpAddr::V4(Ipv4Addr::LOCALHOST),
            IpAddr::V6(a) if a.is_unspecified() => IpAddr::V6(Ipv6Addr::LOCALHOST),
            ip => ip,
        };
        let _ = TcpStream::connect_timeout(
            &SocketAddr::new(wake, self.shared.addr.port()),
            Duration::from_secs(1),
        );
        if let Some(h) = self.accept.take() {
            let _ = h.join();
        }
    }
}

fn bind(opts: &ServeOptions) -> Result<TcpListener> {
    let try_port = |port: u16| TcpListener::bind(SocketAddr::new(opts.host, port));
    let cannot = |port: u16, e: std::io::Error| {
        if e.kind() == std::io::ErrorKind::AddrInUse {
            Error::InvalidArgument(format!(
                "port {port} on {} is already in use: pick another with --port, or --port 0 for any free one",
                opts.host
            ))
        } else {
            Error::InvalidArgument(format!("cannot listen on {}:{port}: {e}", opts.host))
        }
    };
    match opts.port {
        Port::Exact(p) => try_port(p).map_err(|e| cannot(p, e)),
        Port::FirstFreeFrom(first) => {
            let last = first.saturating_add(PORT_TRIES);
            for p in first..=last {
                match try_port(p) {
                    Ok(l) => {
                        if p != first {
                            tracing::info!("port {first} is in use; serving on {p}");
                        }
                        return Ok(l);
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::AddrInUse => continue,
                    Err(e) => return Err(cannot(p, e)),
                }
            }
            Err(Error::InvalidArgument(format!(
                "ports {first} to {last} on {} are all in use: pick one with --port, or --port 0 for any free one",
                opts.host
            )))
        }
    }
}

/// Counts a connection for as long as it lives.
struct ConnectionSlot(Arc<Shared>);

impl Drop for ConnectionSlot {
    fn drop(&mut self) {
        self.0.connections.fetch_sub(1, Ordering::SeqCst);
    }
}

fn accept_loop(listener: TcpListener, shared: Arc<Shared>) {
    for stream in listener.incoming() {
        if shared.stop.load(Ordering::SeqCst) {
            break;
        }
        let Ok(mut stream) = stream else { continue };
        if shared.connections.fetch_add(1, Ordering::SeqCst) >= MAX_CONNECTIONS {
            shared.connections.fetch_sub(1, Ordering::SeqCst);
            let _ = stream.set_write_timeout(Some(Duration::from_secs(1)));
            let _ = http::write_text(&mut stream, 503, false, &[]);
            continue;
        }
        let slot = ConnectionSlot(shared.clone());
        let spawned = std::thread::Builder::new()
            .name("view-conn".into())
            .spawn(move || serve_connection(stream, &slot.0));
        if let Err(e) = spawned {
            tracing::warn!("cannot start a connection thread: {e}");
        }
    }
}

fn serve_connection(mut stream: TcpStream, shared: &Shared) {
    let _ = stream.set_read_timeout(Some(READ_TIMEOUT));
    let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
    let result = http::read_head(&mut stream)
        .and_then(|head| http::parse_head(&head))
        .map_err(|e| match e {
            HeadError::Closed => Ok(()),
            HeadError::Malformed => http::write_text(&mut stream, 400, false, &[]),
            HeadError::TooLarge => http::write_text(&mut stream, 431, false, &[]),
            HeadError::Version => http::write_text(&mut stream, 505, false, &[]),
        });
    if let Ok(req) = result {
        if let Err(e) = respond(&mut stream, shared, &req) {
            tracing::debug!(target = %req.target, "response cut short: {e}");
        }
    }
    let _ = stream.flush();
    let _ = stream.shutdown(Shutdown::Write);
    // Drain what the client still sends (briefly), so closing does not
    // reset a connection whose response it has not read yet.
    let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
    let mut sink = [0u8; 1024];
    while matches!(stream.read(&mut sink), Ok(n) if n > 0) {}
}

/// Whether `host` (a Host header) names this machine's loopback at `port`.
fn loopback_host(host: &str, port: u16) -> bool {
    let port = port.to_string();
    ["127.0.0.1", "localhost", "[::1]"]
        .iter()
        .any(|name| host.eq_ignore_ascii_case(&format!("{name}:{port}")))
}

fn respond(out: &mut TcpStream, shared: &Shared, req: &Request) -> std::io::Result<()> {
    let Some(method) = req.method else {
        return http::write_text(out, 405, false, &[("Allow", "GET, HEAD")]);
    };
    let head_only = method == Method::Head;
    if shared.loopback {
        let ok = req
            .host
            .as_deref()
            .is_some_and(|h| loopback_host(h, shared.addr.port()));
        if !ok {
            tracing::warn!(host = ?req.host, "refused a request for another host name (DNS rebinding guard)");
            return http::write_text(out, 403, head_only, &[]);
        }
    }
    let Some(path) = http::served_path(req) else {
        tracing::warn!(target = %req.target, "refused a request outside the served set");
        return http::write_text(out, 404, head_only, &[]);
    };
    match path {
        "/api/report" => {
            record_report(shared, req.query());
            out.write_all(http::response_head(204, None, None, &[]).as_bytes())?;
            return out.flush();
        }
        "/api/wait" => {
            let session = http::query_value(req.query(), "session").unwrap_or_default();
            let got = wait_report(shared, WAIT_LIMIT, |r| {
                r.session == session && WAIT_ENDS.contains(&r.event.as_str())
            });
            if got.is_none() {
                tracing::warn!(%session, "the page reported neither a first frame nor its message within {WAIT_LIMIT:?}");
            }
            out.write_all(http::response_head(204, None, None, &[]).as_bytes())?;
            return out.flush();
        }
        _ => {}
    }
    match shared.site.lookup(path) {
        Some(Content::Bytes {
            content_type,
            bytes,
        }) => {
            out.write_all(
                http::response_head(200, Some(content_type), Some(bytes.len() as u64), &[])
                    .as_bytes(),
            )?;
            if !head_only {
                out.write_all(bytes)?;
            }
            out.flush()
        }
        Some(Content::File(file)) => {
            let opened = file
                .current()
                .and_then(|p| std::fs::File::open(p).ok())
                .and_then(|f| Some((f.metadata().ok()?.len(), f)));
            let Some((len, f)) = opened else {
                tracing::warn!(path = %file.path.display(), "served file moved, or is now a link elsewhere: 404");
                return http::write_text(out, 404, head_only, &[]);
            };
            out.write_all(
                http::response_head(200, Some("application/octet-stream"), Some(len), &[])
                    .as_bytes(),
            )?;
            if !head_only {
                // Exactly the announced length, even if the file grows.
                std::io::copy(&mut f.take(len), out)?;
            }
            out.flush()
        }
        None => http::write_text(out, 404, head_only, &[]),
    }
}

fn record_report(shared: &Shared, query: &str) {
    let field = |k: &str| {
        let v = http::query_value(query, k).unwrap_or_default();
        v.chars().take(REPORT_FIELD_CHARS).collect::<String>()
    };
    let report = Report {
        session: field("session"),
        event: field("event"),
        detail: field("detail"),
    };
    if report.event == "error" {
        tracing::warn!(session = %report.session, "page error: {}", report.detail);
    } else {
        tracing::info!(session = %report.session, "page: {} {}", report.event, report.detail);
    }
    if let Ok(mut r) = shared.reports.lock() {
        if r.len() >= MAX_REPORTS {
            r.remove(0);
        }
        r.push(report);
    }
    shared.reported.notify_all();
}

fn wait_report(
    shared: &Shared,
    timeout: Duration,
    pred: impl Fn(&Report) -> bool,
) -> Option<Report> {
    let deadline = Instant::now() + timeout;
    let mut reports = shared.reports.lock().ok()?;
    loop {
        if let Some(r) = reports.iter().find(|r| pred(r)) {
            return Some(r.clone());
        }
        let now = Instant::now();
        if now >= deadline || shared.stop.load(Ordering::SeqCst) {
            return None;
        }
        reports = shared
            .reported
            .wait_timeout(reports, deadline - now)
            .ok()?
            .0;
    }
}
