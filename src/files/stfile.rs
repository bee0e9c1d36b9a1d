//! Minimal streaming safetensors: header reading and atomic writing.
//!
//! Layout: `u64 LE header length n`, `n` bytes of JSON
//! `{name: {dtype, shape, data_offsets: [begin, end]}, "__metadata__": {str: str}}`
//! (offsets relative to the first byte after the header), then the data.
//! Only the header is read on open, so a 13 GB weights file costs a few
//! hundred kilobytes until tensors are asked for one by one.
//!
//! Writers stream into a temporary file next to the target and rename it into
//! place on [`StWriter::finish`]; a writer dropped before that removes the
//! temporary file, so a failed run leaves nothing at the output path.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde_json::{Map, Value};

use crate::{Error, Result};

/// Largest header accepted (the safetensors crate's own limit).
pub const MAX_HEADER: u64 = 100 << 20;

/// Bytes per element of a safetensors dtype string, `None` if unknown.
pub fn dtype_size(dtype: &str) -> Option<usize> {
    Some(match dtype {
        "F64" | "I64" | "U64" => 8,
        "F32" | "I32" | "U32" => 4,
        "F16" | "BF16" | "I16" | "U16" => 2,
        "I8" | "U8" | "BOOL" | "F8_E4M3" | "F8_E5M2" => 1,
        _ => return None,
    })
}

/// One tensor of a file: name, dtype string, shape and absolute byte range.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<usize>,
    /// Absolute offset of the first byte in the file.
    pub start: u64,
    /// Absolute offset one past the last byte.
    pub end: u64,
}

impl Entry {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn len(&self) -> u64 {
        self.end - self.start
    }
    pub fn is_empty(&self) -> bool {
        self.start == self.end
    }
}

/// The parsed header of a safetensors file.
#[derive(Debug, Clone)]
pub struct Header {
    pub path: PathBuf,
    pub metadata: BTreeMap<String, String>,
    pub entries: BTreeMap<String, Entry>,
    pub file_len: u64,
}

fn file_err(path: &Path, message: impl Into<String>) -> Error {
    Error::File {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn too_short(path: &Path, file_len: u64) -> Error {
    file_err(
        path,
        format!("not a safetensors file: {file_len} bytes, shorter than the 8-byte header length"),
    )
}

/// The header length `n` of the 8-byte prefix `len`, checked against the
/// file's length and [`MAX_HEADER`].
fn header_len(path: &Path, file_len: u64, len: [u8; 8]) -> Result<u64> {
    let n = u64::from_le_bytes(len);
    if n > MAX_HEADER || n > file_len - 8 {
        return Err(file_err(
            path,
            format!(
                "not a safetensors file (or truncated): header length {n} exceeds the file's {} remaining bytes or the {MAX_HEADER}-byte limit",
                file_len - 8
            ),
        ));
    }
    Ok(n)
}

/// Open `path` and read its header, checking that every tensor's byte range
/// matches its dtype and shape, lies inside the file and overlaps no other.
pub fn read_header(path: &Path) -> Result<(File, Header)> {
    let mut file = super::input::open(path)?;
    let file_len = file.metadata().map_err(io_err(path))?.len();
    if file_len < 8 {
        return Err(too_short(path, file_len));
    }
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(io_err(path))?;
    let n = header_len(path, file_len, len)?;
    let mut text = vec![0u8; n as usize];
    file.read_exact(&mut text).map_err(io_err(path))?;
    let header = parse_header(path, &text, file_len)?;
    Ok((file, header))
}

/// [`read_header`] of a whole file held in memory (`path` only names it in
/// errors): the same checks and messages, no file system access. The
/// entries' `start..end` index `bytes`.
pub fn header_from_bytes(path: &Path, bytes: &[u8]) -> Result<Header> {
    let file_len = bytes.len() as u64;
    if file_len < 8 {
        return Err(too_short(path, file_len));
    }
    let mut len = [0u8; 8];
    len.copy_from_slice(&bytes[..8]);
    let n = header_len(path, file_len, len)?;
    parse_header(path, &bytes[8..8 + n as usize], file_len)
}

/// Parse and check the JSON header `text` (the `n` bytes after the length)
/// of a file of `file_len` bytes.
fn parse_header(path: &Path, text: &[u8], file_len: u64) -> Result<Header> {
    let n = text.len() as u64;
    let root: Value = serde_json::from_slice(text).map_err(|e| {
        file_err(
            path,
            format!("not a safetensors file: header is not JSON: {e}"),
        )
    })?;
    let obj = root
        .as_object()
        .ok_or_else(|| file_err(path, "not a safetensors file: header is not a JSON object"))?;
    let data_start = 8 + n;

    let mut metadata = BTreeMap::new();
    let mut entries = BTreeMap::new();
    for (name, v) in obj {
        if name == "__metadata__" {
            let m = v
                .as_object()
                .ok_or_else(|| file_err(path, "__metadata__ is not a JSON object"))?;
            for (k, s) in m {
                let s = s.as_str().ok_or_else(|| {
                    file_err(path, format!("__metadata__ value `{k}` is not a string"))
                })?;
                metadata.insert(k.clone(), s.to_string());
            }
            continue;
        }
        let bad = |message: String| Error::Tensor {
            file: path.display().to_string(),
            name: name.clone(),
            message,
        };
        let dtype = v
            .get("dtype")
            .and_then(Value::as_str)
            .ok_or_else(|| bad("header entry has no string `dtype`".into()))?
            .to_string();
        let shape: Vec<usize> = v
            .get("shape")
            .and_then(|s| serde_json::from_value(s.clone()).ok())
            .ok_or_else(|| bad("header entry has no integer list `shape`".into()))?;
        let offs: [u64; 2] = v
            .get("data_offsets")
            .and_then(|s| serde_json::from_value(s.clone()).ok())
            .ok_or_else(|| bad("header entry has no `data_offsets: [begin, end]`".into()))?;
        let size = dtype_size(&dtype).ok_or_else(|| bad(format!("unknown dtype {dtype}")))?;
        let bytes = shape
            .iter()
            .try_fold(size as u64, |acc, &d| acc.checked_mul(d as u64))
            .ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
        if offs[1] < offs[0] || offs[1] - offs[0] != bytes {
            return Err(bad(format!(
                "data_offsets {offs:?} hold {} bytes, but {dtype} {shape:?} needs {bytes}",
                offs[1].wrapping_sub(offs[0])
            )));
        }
        let (start, end) = (data_start + offs[0], data_start + offs[1]);
        if end > file_len {
            return Err(file_err(
                path,
                format!(
                    "truncated: tensor `{name}` ends at byte {end}, but the file has only {file_len} bytes"
                ),
            ));
        }
        entries.insert(
            name.clone(),
            Entry {
                name: name.clone(),
                dtype,
                shape,
                start,
                end,
            },
        );
    }

    let mut ranges: Vec<&Entry> = entries.values().filter(|e| !e.is_empty()).collect();
    ranges.sort_by_key(|e| e.start);
    for w in ranges.windows(2) {
        if w[1].start < w[0].end {
            return Err(file_err(
                path,
                format!("tensors `{}` and `{}` overlap", w[0].name, w[1].name),
            ));
        }
    }
    Ok(Header {
        path: path.to_path_buf(),
        metadata,
        entries,
        file_len,
    })
}

/// Read one tensor's bytes (seek + read of just that range).
pub fn read_entry(file: &mut File, path: &Path, e: &Entry) -> Result<Vec<u8>> {
    let mut buf = vec![0u8; e.len() as usize];
    file.seek(SeekFrom::Start(e.start)).map_err(io_err(path))?;
    file.read_exact(&mut buf).map_err(io_err(path))?;
    Ok(buf)
}

/// What a writer is told about each tensor up front.
#[derive(Debug, Clone)]
pub struct Planned {
    pub name: String,
    pub dtype: &'static str,
    pub shape: Vec<usize>,
}

/// A streaming, atomic safetensors writer. The header is written first, with
/// offsets from the plan; then tensors' bytes follow in plan order.
pub struct StWriter {
    out: PathBuf,
    tmp: PathBuf,
    file: Option<BufWriter<File>>,
    /// Bytes each planned tensor takes, in order.
    sizes: Vec<(String, u64)>,
    current: usize,
    written_in_current: u64,
}

impl StWriter {
    /// Create the temporary file and write the header for `plan`.
    pub fn create(
        out: &Path,
        metadata: &BTreeMap<String, String>,
        plan: &[Planned],
    ) -> Result<StWriter> {
        let mut header = Map::new();
        let mut sizes = Vec::with_capacity(plan.len());
        let mut offset = 0u64;
        for p in plan {
            let size = dtype_size(p.dtype)
                .ok_or_else(|| Error::Internal(format!("unknown dtype {}", p.dtype)))?;
            let bytes = (size * p.shape.iter().product::<usize>()) as u64;
            let mut e = Map::new();
            e.insert("dtype".into(), Value::from(p.dtype));
            e.insert("shape".into(), Value::from(p.shape.clone()));
            e.insert(
                "data_offsets".into(),
                Value::from(vec![offset, offset + bytes]),
            );
            if header.insert(p.name.clone(), Value::Object(e)).is_some() {
                return Err(Error::Internal(format!(
                    "tensor `{}` planned twice",
                    p.name
                )));
            }
            sizes.push((p.name.clone(), bytes));
            offset += bytes;
        }
        if !metadata.is_empty() {
            let m: Map<String, Value> = metadata
                .iter()
                .map(|(k, v)| (k.clone(), Value::from(v.as_str())))
                .collect();
            header.insert("__metadata__".into(), Value::Object(m));
        }
        let mut text = serde_json::to_vec(&Value::Object(header))
            .map_err(|e| Error::Internal(format!("header JSON: {e}")))?;
        // Pad with spaces so the data starts 8-byte aligned.
        text.resize(text.len().div_ceil(8) * 8, b' ');

        let (tmp, f) = temp_beside(out)?;
        let mut w = StWriter {
            out: out.to_path_buf(),
            tmp,
            file: Some(BufWriter::with_capacity(1 << 20, f)),
            sizes,
            current: 0,
            written_in_current: 0,
        };
        w.raw(&(text.len() as u64).to_le_bytes())?;
        w.raw(&text)?;
        w.skip_empty();
        Ok(w)
    }

    fn raw(&mut self, bytes: &[u8]) -> Result<()> {
        let tmp = self.tmp.clone();
        self.file
            .as_mut()
            .ok_or_else(|| Error::Internal("writer already finished".into()))?
            .write_all(bytes)
            .map_err(io_err(&tmp))
    }

    fn skip_empty(&mut self) {
        while self.current < self.sizes.len()
            && self.written_in_current == self.sizes[self.current].1
        {
            self.current += 1;
            self.written_in_current = 0;
        }
    }

    /// Name of the tensor the next bytes belong to (None when all are written).
    pub fn next_tensor(&self) -> Option<&str> {
        self.sizes.get(self.current).map(|(n, _)| n.as_str())
    }

    /// Append bytes of the current tensor (a tensor may come in several
    /// pieces; a piece may not cross into the next tensor).
    pub fn write(&mut self, bytes: &[u8]) -> Result<()> {
        let Some((name, size)) = self.sizes.get(self.current).cloned() else {
            return Err(Error::Internal("more bytes than planned".into()));
        };
        if self.written_in_current + bytes.len() as u64 > size {
            return Err(Error::Internal(format!(
                "tensor `{name}`: {} bytes written into {size}",
                self.written_in_current + bytes.len() as u64
            )));
        }
        self.raw(bytes)?;
        self.written_in_current += bytes.len() as u64;
        self.skip_empty();
        Ok(())
    }

    /// Flush, sync and rename into place.
    pub fn finish(mut self) -> Result<()> {
        if let Some((name, _)) = self.sizes.get(self.current) {
            return Err(Error::Internal(format!(
                "tensor `{name}` was not fully written"
            )));
        }
        let Some(f) = self.file.take() else {
            return Err(Error::Internal("writer already finished".into()));
        };
        let done = (|| {
            let f = f.into_inner().map_err(|e| Error::Io {
                path: self.tmp.clone(),
                source: e.into_error(),
            })?;
            f.sync_all().map_err(io_err(&self.tmp))?;
            drop(f);
            std::fs::rename(&self.tmp, &self.out).map_err(io_err(&self.out))
        })();
        if done.is_err() {
            let _ = std::fs::remove_file(&self.tmp);
        }
        done
    }
}

impl Drop for StWriter {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// One in-memory tensor to write.
pub struct Blob<'a> {
    pub name: &'a str,
    pub dtype: &'static str,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

/// Write small in-memory tensors atomically.
pub fn write_blobs(out: &Path, metadata: &BTreeMap<String, String>, blobs: &[Blob]) -> Result<()> {
    let plan: Vec<Planned> = blobs
        .iter()
        .map(|b| Planned {
            name: b.name.to_string(),
            dtype: b.dtype,
            shape: b.shape.clone(),
        })
        .collect();
    let mut w = StWriter::create(out, metadata, &plan)?;
    for b in blobs {
        w.write(&b.bytes)?;
    }
    w.finish()
}

/// A new temporary file beside `out`, `.<name>.partial-<pid>-<n>`, created
/// exclusively (`create_new`: never an existing file, never through a
/// symbolic link), `n` counting up past names other writers hold.
pub fn temp_beside(out: &Path) -> Result<(PathBuf, File)> {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let name = out
        .file_name()
        .ok_or_else(|| Error::arg("write", out.display().to_string(), "not a file path"))?;
    loop {
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut tmp_name = std::ffi::OsString::from(".");
        tmp_name.push(name);
        tmp_name.push(format!(".partial-{}-{n}", std::process::id()));
        let tmp = out.with_file_name(tmp_name);
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
        {
            Ok(f) => return Ok((tmp, f)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 1 << 20 => continue,
            Err(e) => return Err(io_err(&tmp)(e)),
        }
    }
}

/// Write `bytes` to `out` atomically (any file, not only safetensors): a
/// temporary file beside it ([`temp_beside`]), synced, renamed into place;
/// removed on error.
pub fn write_atomic(out: &Path, bytes: &[u8]) -> Result<()> {
    let (tmp, f) = temp_beside(out)?;
    let done = (|| {
        let mut f = f;
        f.write_all(bytes).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
        drop(f);
        std::fs::rename(&tmp, out).map_err(io_err(out))
    })();
    if done.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    done
}
