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
    let header = serde_json::to_vec(header)
        .map_err(|e| Error::invalid(format!("{}: header: {e}", path.display())))?;
    let mut bytes = Vec::with_capacity(magic.len() + 4 + header.len() + body.len());
    bytes.extend_from_slice(magic);
    bytes.extend_from_slice(&(header.len() as u32).to_le_bytes());
    bytes.extend_from_slice(&header);
    bytes.extend_from_slice(body);
    write_atomic(path, &bytes)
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

/// True when the file at `path` starts with `magic`.
pub fn sniff(path: &Path, magic: &[u8]) -> bool {
    use std::io::Read;
    let mut head = vec![0u8; magic.len()];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut head))
        .is_ok()
        && head == magic
}
