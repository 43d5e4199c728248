//! Cache files with a JSON header, in one framing: magic bytes, a
//! little-endian u32 header length, the header as JSON, then the body. The
//! thesis network's embedding cache (`.emb`) and the dense matcher's
//! descriptor cache (`.desc`) are both written this way; each checks its
//! own body against its header.

use crate::error::{Error, Result};
use crate::io::write_atomic;
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::path::Path;

/// Writes `magic`, `header` and `body` to `path` (atomically).
pub fn write<H: Serialize>(path: &Path, magic: &[u8], header: &H, body: &[u8]) -> Result<()> {
    let mut bytes = head(path, magic, header, 1)?;
    bytes.extend_from_slice(body);
    write_atomic(path, &bytes)
}

/// The bytes before the body: `magic`, the header's length and the header,
/// padded with spaces (which JSON ignores) so that the body starts at a
/// multiple of `align` bytes, for a body read in place from a memory map.
/// `path` names the file in an error.
pub fn head<H: Serialize>(path: &Path, magic: &[u8], header: &H, align: usize) -> Result<Vec<u8>> {
    let mut json = serde_json::to_vec(header)
        .map_err(|e| Error::invalid(format!("{}: header: {e}", path.display())))?;
    let used = magic.len() + 4 + json.len();
    json.resize(json.len() + (align - used % align) % align, b' ');
    let mut bytes = Vec::with_capacity(magic.len() + 4 + json.len());
    bytes.extend_from_slice(magic);
    bytes.extend_from_slice(&(json.len() as u32).to_le_bytes());
    bytes.extend_from_slice(&json);
    Ok(bytes)
}

/// Reads only the header of a framed file already open as `file`: the
/// header and the offset where the body starts. Errors name `path` and
/// `what` the file should be.
pub fn read_head<H: DeserializeOwned>(
    path: &Path,
    file: &mut std::fs::File,
    magic: &[u8],
    what: &'static str,
) -> Result<(H, u64)> {
    use std::io::Read;
    let bad = |r: String| Error::format(path, what, r);
    let mut start = vec![0u8; magic.len() + 4];
    if file.read_exact(&mut start).is_err() || &start[..magic.len()] != magic {
        let tag = String::from_utf8_lossy(magic).trim().to_string();
        return Err(bad(format!("not a marsloc {what} (no {tag} header)")));
    }
    let hlen = u32::from_le_bytes(start[magic.len()..].try_into().expect("4 bytes")) as usize;
    let mut json = vec![0u8; hlen];
    file.read_exact(&mut json)
        .map_err(|_| bad("truncated header".into()))?;
    let header = serde_json::from_slice(&json).map_err(|e| bad(format!("bad header: {e}")))?;
    Ok((header, (start.len() + hlen) as u64))
}

/// Reads a file written by [`write`] with the same `magic`: its header and
/// its body. Errors name the file and `what` it should be.
pub fn read<H: DeserializeOwned>(
    path: &Path,
    magic: &[u8],
    what: &'static str,
) -> Result<(H, Vec<u8>)> {
    let mut bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |r: String| Error::format(path, what, r);
    if bytes.len() < magic.len() + 4 || &bytes[..magic.len()] != magic {
        let tag = String::from_utf8_lossy(magic).trim().to_string();
        return Err(bad(format!("not a marsloc {what} (no {tag} header)")));
    }
    let at = magic.len();
    let hlen = u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes")) as usize;
    let body = at + 4 + hlen;
    if bytes.len() < body {
        return Err(bad("truncated header".into()));
    }
    let header: H = serde_json::from_slice(&bytes[at + 4..body])
        .map_err(|e| bad(format!("bad header: {e}")))?;
    Ok((header, bytes.split_off(body)))
}

/// True when the file at `path` starts with `magic` (or any prefix of it
/// given, such as a format's name without its version).
pub fn sniff(path: &Path, magic: &[u8]) -> bool {
    use std::io::Read;
    let mut head = vec![0u8; magic.len()];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut head))
        .is_ok()
        && head == magic
}
