//! One member of a gzip-compressed tar archive (a Python source
//! distribution), streamed: the members before it are decompressed and
//! skipped, nothing is written to disk. Reads ustar and GNU headers with
//! POSIX (pax) and GNU long names, which covers what Python's `tarfile`
//! and GNU tar write.

use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};

const BLOCK: usize = 512;

/// Larger members are not what this reader is for (and would be a
/// corrupt size field more often than a real file).
const MAX_MEMBER_BYTES: u64 = 1 << 30;

/// A numeric header field: octal text, or GNU's base-256 when the top bit
/// of its first byte is set.
fn number(field: &[u8]) -> Option<u64> {
    if field.first().is_some_and(|&b| b & 0x80 != 0) {
        let mut v: u64 = (field[0] & 0x7f) as u64;
        for &b in &field[1..] {
            v = v.checked_mul(256)?.checked_add(b as u64)?;
        }
        return Some(v);
    }
    let text: Vec<u8> = field
        .iter()
        .copied()
        .skip_while(|&b| b == b' ')
        .take_while(|&b| b != 0 && b != b' ')
        .collect();
    if text.is_empty() {
        return Some(0);
    }
    u64::from_str_radix(std::str::from_utf8(&text).ok()?, 8).ok()
}

fn c_string(field: &[u8]) -> String {
    let end = field.iter().position(|&b| b == 0).unwrap_or(field.len());
    String::from_utf8_lossy(&field[..end]).into_owned()
}

/// The `path` record of a pax extended header, if it has one.
fn pax_path(data: &[u8]) -> Option<String> {
    let mut rest = data;
    while !rest.is_empty() {
        let space = rest.iter().position(|&b| b == b' ')?;
        let len: usize = std::str::from_utf8(&rest[..space]).ok()?.parse().ok()?;
        if len <= space || len > rest.len() {
            return None;
        }
        let record = &rest[space + 1..len];
        let record = record.strip_suffix(b"\n").unwrap_or(record);
        if let Some(v) = record.strip_prefix(b"path=") {
            return Some(String::from_utf8_lossy(v).into_owned());
        }
        rest = &rest[len..];
    }
    None
}

/// The first regular file of the `.tar.gz` at `path` whose name `wanted`
/// accepts, as (name, bytes); None when the archive has none.
pub fn read_member(
    path: &Path,
    wanted: impl Fn(&str) -> bool,
) -> Result<Option<(String, Vec<u8>)>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut r = flate2::read::GzDecoder::new(std::io::BufReader::new(file));
    let bad = |m: String| Error::bad_file(path, m);
    let io = |e: std::io::Error| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            Error::bad_file(path, "truncated tar.gz archive")
        } else {
            Error::bad_file(path, format!("not a readable tar.gz archive: {e}"))
        }
    };
    let mut next_name: Option<String> = None;
    let mut header = [0u8; BLOCK];
    loop {
        r.read_exact(&mut header).map_err(io)?;
        if header.iter().all(|&b| b == 0) {
            return Ok(None);
        }
        // The checksum counts its own field as eight spaces.
        let stored =
            number(&header[148..156]).ok_or_else(|| bad("tar header checksum field".into()))?;
        let sum: u64 = header
            .iter()
            .enumerate()
            .map(|(i, &b)| {
                if (148..156).contains(&i) {
                    b' ' as u64
                } else {
                    b as u64
                }
            })
            .sum();
        if sum != stored {
            return Err(bad(format!(
                "corrupt tar header (checksum {sum}, stored {stored})"
            )));
        }
        let size = number(&header[124..136]).ok_or_else(|| bad("tar header size field".into()))?;
        if size > MAX_MEMBER_BYTES {
            return Err(bad(format!("tar member of {size} bytes")));
        }
        let padded = size.div_ceil(BLOCK as u64) * BLOCK as u64;
        let kind = header[156];
        let mut name = c_string(&header[0..100]);
        if &header[257..262] == b"ustar" {
            let prefix = c_string(&header[345..500]);
            if !prefix.is_empty() && kind != b'L' {
                name = format!("{prefix}/{name}");
            }
        }
        let name = next_name.take().unwrap_or(name);
        let read_data = |r: &mut dyn Read| -> Result<Vec<u8>> {
            let mut data = vec![0u8; size as usize];
            r.read_exact(&mut data).map_err(io)?;
            let mut pad = vec![0u8; (padded - size) as usize];
            r.read_exact(&mut pad).map_err(io)?;
            Ok(data)
        };
        match kind {
            b'x' => next_name = pax_path(&read_data(&mut r)?),
            b'L' => next_name = Some(c_string(&read_data(&mut r)?)),
            b'0' | 0 if wanted(&name) => return Ok(Some((name, read_data(&mut r)?))),
            _ => {
                let skipped =
                    std::io::copy(&mut (&mut r).take(padded), &mut std::io::sink()).map_err(io)?;
                if skipped != padded {
                    return Err(bad("truncated tar.gz archive".into()));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn header(name: &str, size: usize, kind: u8) -> [u8; BLOCK] {
        let mut h = [0u8; BLOCK];
        h[..name.len()].copy_from_slice(name.as_bytes());
        h[124..135].copy_from_slice(format!("{size:011o}").as_bytes());
        h[156] = kind;
        h[257..263].copy_from_slice(b"ustar\0");
        h[148..156].copy_from_slice(b"        ");
        let sum: u32 = h.iter().map(|&b| b as u32).sum();
        h[148..155].copy_from_slice(format!("{sum:06o}\0").as_bytes());
        h
    }

    fn member(out: &mut Vec<u8>, name: &str, data: &[u8], kind: u8) {
        out.extend(header(name, data.len(), kind));
        out.extend(data);
        out.resize(out.len().div_ceil(BLOCK) * BLOCK, 0);
    }

    fn gz(tar: &[u8]) -> Vec<u8> {
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        e.write_all(tar).unwrap();
        e.finish().unwrap()
    }

    #[test]
    fn finds_a_member_past_others_and_by_a_pax_name() {
        let mut tar = Vec::new();
        member(&mut tar, "pkg/README.md", b"hello", b'0');
        let long = format!("pkg/{}/w.ckpt", "d".repeat(120));
        let record = format!("path={long}\n");
        let n = record.len() + 4; // "NNN " + record, a three-digit length
        member(&mut tar, "pax", format!("{n} {record}").as_bytes(), b'x');
        member(&mut tar, "truncated-name", b"weights", b'0');
        tar.extend([0u8; 2 * BLOCK]);
        let dir = std::env::temp_dir().join(format!("omnisplat-targz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.tar.gz");
        std::fs::write(&path, gz(&tar)).unwrap();
        let (name, data) = read_member(&path, |n| n.ends_with("/w.ckpt"))
            .unwrap()
            .unwrap();
        assert_eq!((name, data), (long, b"weights".to_vec()));
        assert!(read_member(&path, |n| n == "nothing").unwrap().is_none());

        // A cut archive and a flipped header byte are errors naming the file.
        let full = gz(&tar);
        std::fs::write(&path, &full[..full.len() / 3]).unwrap();
        let e = read_member(&path, |n| n == "nothing")
            .unwrap_err()
            .to_string();
        assert!(e.contains("a.tar.gz") && e.contains("truncated"), "{e}");
        let mut bent = tar.clone();
        bent[3] ^= 1;
        std::fs::write(&path, gz(&bent)).unwrap();
        let e = read_member(&path, |_| true).unwrap_err().to_string();
        assert!(e.contains("checksum"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
