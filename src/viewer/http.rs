//! The little HTTP/1.1 the viewer needs: read one request head, write one
//! response, close. GET and HEAD only; every response says
//! `Connection: close`, so there is no keep-alive or pipelining state to
//! get wrong, and bodies are either small buffers or files streamed with
//! their length known up front.
//!
//! Request paths are checked before routing ([`served_path`]): the server
//! maps exact URL strings to content, and every URL it serves is plain
//! ASCII (letters, digits, `. _ ~ - /`), so anything else (a `..`
//! segment, `//`, a backslash, a percent escape of any kind: `%2e%2e%2f`,
//! `%2F`, `%252e`) can only be an attempt to reach something else and is
//! answered 404 without being decoded.

use std::io::{Read, Write};
use std::time::{SystemTime, UNIX_EPOCH};

/// Largest request head accepted (request line and headers).
pub const MAX_HEAD_BYTES: usize = 16 * 1024;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    Get,
    Head,
}

/// A parsed request head.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    /// None for a method other than GET and HEAD (answered 405).
    pub method: Option<Method>,
    /// The request target as sent, query included.
    pub target: String,
    /// The `Host` header, if any.
    pub host: Option<String>,
    /// HTTP/1.1 (true) or HTTP/1.0.
    pub http11: bool,
}

impl Request {
    /// The target's path (before `?`).
    pub fn path(&self) -> &str {
        self.target.split('?').next().unwrap_or("")
    }

    /// The target's query (after the first `?`), empty when there is none.
    pub fn query(&self) -> &str {
        self.target.split_once('?').map_or("", |(_, q)| q)
    }
}

/// Why a request head could not be parsed: the status to answer with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeadError {
    /// The peer closed (or timed out) before a whole head arrived: no answer.
    Closed,
    /// 400.
    Malformed,
    /// 431.
    TooLarge,
    /// 505.
    Version,
}

/// Read bytes until the blank line that ends the head. Whatever follows it
/// (a body a GET should not have) is ignored: the connection closes after
/// the response anyway.
pub fn read_head(stream: &mut impl Read) -> Result<Vec<u8>, HeadError> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        let n = stream.read(&mut chunk).map_err(|_| HeadError::Closed)?;
        if n == 0 {
            return Err(HeadError::Closed);
        }
        // Only the new bytes (and the three before them) can complete the
        // terminator.
        let from = buf.len().saturating_sub(3);
        buf.extend_from_slice(&chunk[..n]);
        if let Some(end) = find(&buf[from..], b"\r\n\r\n") {
            buf.truncate(from + end + 4);
            return Ok(buf);
        }
        if buf.len() > MAX_HEAD_BYTES {
            return Err(HeadError::TooLarge);
        }
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Parse a head read by [`read_head`].
pub fn parse_head(head: &[u8]) -> Result<Request, HeadError> {
    if head.len() > MAX_HEAD_BYTES + 4 {
        return Err(HeadError::TooLarge);
    }
    let text = std::str::from_utf8(head).map_err(|_| HeadError::Malformed)?;
    let mut lines = text.split("\r\n");
    let request_line = lines.next().ok_or(HeadError::Malformed)?;
    let parts: Vec<&str> = request_line.split(' ').collect();
    let [method, target, version] = parts[..] else {
        return Err(HeadError::Malformed);
    };
    if method.is_empty() || !method.bytes().all(|b| b.is_ascii_uppercase()) || target.is_empty() {
        return Err(HeadError::Malformed);
    }
    let http11 = match version {
        "HTTP/1.1" => true,
        "HTTP/1.0" => false,
        v if v.starts_with("HTTP/") => return Err(HeadError::Version),
        _ => return Err(HeadError::Malformed),
    };
    let mut host = None;
    for line in lines {
        if line.is_empty() {
            continue;
        }
        let (name, value) = line.split_once(':').ok_or(HeadError::Malformed)?;
        // RFC 9112: no whitespace between a field name and its colon.
        if name.is_empty() || name.bytes().any(|b| b.is_ascii_whitespace()) {
            return Err(HeadError::Malformed);
        }
        if name.eq_ignore_ascii_case("host") {
            if host.is_some() {
                return Err(HeadError::Malformed);
            }
            host = Some(value.trim().to_string());
        }
    }
    // RFC 9112 §3.2: a 1.1 request without Host gets 400.
    if http11 && host.is_none() {
        return Err(HeadError::Malformed);
    }
    Ok(Request {
        method: match method {
            "GET" => Some(Method::Get),
            "HEAD" => Some(Method::Head),
            _ => None,
        },
        target: target.to_string(),
        host,
        http11,
    })
}

/// The request's path if it can be one the server serves, else None (404).
/// See the module docs for why nothing is decoded.
pub fn served_path(req: &Request) -> Option<&str> {
    let path = req.path();
    let plain = path
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b"._~-/".contains(&b));
    let ok = path.starts_with('/')
        && plain
        && !path.contains("//")
        && !path.split('/').any(|seg| seg == ".." || seg == ".");
    ok.then_some(path)
}

/// The value of `key` in a query string (`a=1&b=2`), percent-decoded
/// (`+` as space), lossily as UTF-8. Only for the page's reports; paths are
/// never decoded.
pub fn query_value(query: &str, key: &str) -> Option<String> {
    query.split('&').find_map(|pair| {
        let (k, v) = pair.split_once('=').unwrap_or((pair, ""));
        (k == key).then(|| percent_decode(v))
    })
}

fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16);
        match b[i] {
            b'%' if i + 2 < b.len() => match (hex(b[i + 1]), hex(b[i + 2])) {
                (Some(h), Some(l)) => {
                    out.push((h * 16 + l) as u8);
                    i += 3;
                    continue;
                }
                _ => out.push(b'%'),
            },
            b'+' => out.push(b' '),
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

pub fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        204 => "No Content",
        400 => "Bad Request",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        503 => "Service Unavailable",
        505 => "HTTP Version Not Supported",
        _ => "Unknown",
    }
}

/// The status line and headers of a response with a body of `length`
/// bytes (None: no body and no Content-Length, as 204 requires).
pub fn response_head(
    status: u16,
    content_type: Option<&str>,
    length: Option<u64>,
    extra: &[(&str, &str)],
) -> String {
    let mut h = format!(
        "HTTP/1.1 {status} {}\r\nDate: {}\r\nServer: omnisplat-view\r\nConnection: close\r\n\
         Cache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\nReferrer-Policy: no-referrer\r\n",
        reason(status),
        http_date(SystemTime::now())
    );
    if let Some(t) = content_type {
        h.push_str(&format!("Content-Type: {t}\r\n"));
    }
    if let Some(n) = length {
        h.push_str(&format!("Content-Length: {n}\r\n"));
    }
    for (k, v) in extra {
        h.push_str(&format!("{k}: {v}\r\n"));
    }
    h.push_str("\r\n");
    h
}

/// A short text response (errors), body omitted for HEAD.
pub fn write_text(
    out: &mut impl Write,
    status: u16,
    head_only: bool,
    extra: &[(&str, &str)],
) -> std::io::Result<()> {
    let body = format!("{status} {}\n", reason(status));
    out.write_all(
        response_head(
            status,
            Some("text/plain; charset=utf-8"),
            Some(body.len() as u64),
            extra,
        )
        .as_bytes(),
    )?;
    if !head_only {
        out.write_all(body.as_bytes())?;
    }
    out.flush()
}

/// `Date` in the IMF-fixdate form HTTP requires (`Sun, 06 Nov 1994
/// 08:49:37 GMT`).
pub fn http_date(t: SystemTime) -> String {
    let secs = t.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Days since 1970-01-01 to a civil date (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    // 1970-01-01 was a Thursday.
    let weekday = ["Thu", "Fri", "Sat", "Sun", "Mon", "Tue", "Wed"][days.rem_euclid(7) as usize];
    let months = [
        "Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec",
    ];
    format!(
        "{weekday}, {day:02} {} {year} {:02}:{:02}:{:02} GMT",
        months[(month - 1) as usize],
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(target: &str) -> Request {
        parse_head(format!("GET {target} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes()).unwrap()
    }

    #[test]
    fn parses_method_target_and_host() {
        let r =
            parse_head(b"HEAD /a?b=1 HTTP/1.1\r\nUser-Agent: t\r\nhost:  h:1 \r\n\r\n").unwrap();
        assert_eq!(r.method, Some(Method::Head));
        assert_eq!(r.path(), "/a");
        assert_eq!(r.query(), "b=1");
        assert_eq!(r.host.as_deref(), Some("h:1"));
        let r = parse_head(b"DELETE / HTTP/1.0\r\n\r\n").unwrap();
        assert_eq!(r.method, None);
        assert!(!r.http11);
    }

    #[test]
    fn refuses_malformed_heads() {
        for head in [
            &b"GET / HTTP/1.1\r\n\r\n"[..], // 1.1 without Host
            b"GET /  HTTP/1.1\r\nHost: x\r\n\r\n",
            b"get / HTTP/1.1\r\nHost: x\r\n\r\n",
            b"GET / HTTP/1.1\r\nHost: x\r\nHost: y\r\n\r\n",
            b"GET / HTTP/1.1\r\nHost : x\r\n\r\n",
            b"GET / HTTP/1.1\r\nno colon\r\n\r\n",
            b"GET / FTP/1.1\r\nHost: x\r\n\r\n",
        ] {
            assert_eq!(parse_head(head), Err(HeadError::Malformed), "{head:?}");
        }
        assert_eq!(
            parse_head(b"GET / HTTP/2.0\r\nHost: x\r\n\r\n"),
            Err(HeadError::Version)
        );
    }

    #[test]
    fn read_head_stops_at_the_blank_line_and_bounds_the_size() {
        let mut s: &[u8] = b"GET / HTTP/1.1\r\nHost: x\r\n\r\nBODY";
        assert_eq!(
            read_head(&mut s).unwrap(),
            b"GET / HTTP/1.1\r\nHost: x\r\n\r\n"
        );
        let big = vec![b'a'; MAX_HEAD_BYTES + 10];
        assert_eq!(read_head(&mut &big[..]), Err(HeadError::TooLarge));
        assert_eq!(
            read_head(&mut &b"GET / HTTP/1.1\r\n"[..]),
            Err(HeadError::Closed)
        );
    }

    #[test]
    fn only_plain_paths_reach_the_router() {
        for ok in ["/", "/index.html", "/files/splat.ply", "/api/report"] {
            assert_eq!(served_path(&req(ok)), Some(ok), "{ok}");
        }
        for bad in [
            "/../etc/passwd",
            "/files/../../x",
            "/./index.html",
            "//etc/passwd",
            "/%2e%2e%2fetc%2fpasswd",
            "/files%2Fsplat.ply",
            "/%252e%252e%252f",
            "/a\\..\\b",
            "http://127.0.0.1/index.html",
            "*",
        ] {
            assert_eq!(served_path(&req(bad)), None, "{bad}");
        }
    }

    #[test]
    fn query_values_are_decoded() {
        assert_eq!(
            query_value("a=1&detail=x%20y+z%2F%E2%9C%93&b", "detail").as_deref(),
            Some("x y z/✓")
        );
        assert_eq!(query_value("a=%zz%4", "a").as_deref(), Some("%zz%4"));
        assert_eq!(query_value("a=1", "b"), None);
    }

    #[test]
    fn dates_are_imf_fixdate() {
        let t = UNIX_EPOCH + std::time::Duration::from_secs(784_111_777);
        assert_eq!(http_date(t), "Sun, 06 Nov 1994 08:49:37 GMT");
        let t = UNIX_EPOCH + std::time::Duration::from_secs(951_782_400); // 2000-02-29
        assert_eq!(http_date(t), "Tue, 29 Feb 2000 00:00:00 GMT");
    }
}
