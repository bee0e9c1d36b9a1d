//! Named arrays files: safetensors files of f32, i32 and u8 arrays keyed by
//! name (the policy's inputs and outputs, Qwen3-VL's and the VAE's outputs,
//! K/V captures), read whole and written atomically (temporary file +
//! rename, [`crate::files::stfile`]).

use std::collections::BTreeMap;
use std::path::Path;

use crate::files::stfile::{self, Blob};
use crate::{Error, Result};

/// The values of one array of an inputs/outputs file.
#[derive(Debug, Clone, PartialEq)]
pub enum ArrayData {
    F32(Vec<f32>),
    I32(Vec<i32>),
    U8(Vec<u8>),
}

impl ArrayData {
    pub fn dtype(&self) -> &'static str {
        match self {
            ArrayData::F32(_) => "F32",
            ArrayData::I32(_) => "I32",
            ArrayData::U8(_) => "U8",
        }
    }
    pub fn len(&self) -> usize {
        match self {
            ArrayData::F32(v) => v.len(),
            ArrayData::I32(v) => v.len(),
            ArrayData::U8(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn to_bytes(&self) -> Vec<u8> {
        match self {
            ArrayData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::I32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::U8(v) => v.clone(),
        }
    }
}

/// One named array: shape and values (C order).
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: ArrayData,
}

impl Array {
    pub fn f32(shape: &[usize], v: Vec<f32>) -> Array {
        Array {
            shape: shape.to_vec(),
            data: ArrayData::F32(v),
        }
    }
    pub fn i32(shape: &[usize], v: Vec<i32>) -> Array {
        Array {
            shape: shape.to_vec(),
            data: ArrayData::I32(v),
        }
    }
    pub fn u8(shape: &[usize], v: Vec<u8>) -> Array {
        Array {
            shape: shape.to_vec(),
            data: ArrayData::U8(v),
        }
    }
    /// The f32 values, if this is an f32 array.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            ArrayData::F32(v) => Some(v),
            _ => None,
        }
    }
    /// The i32 values, if this is an i32 array.
    pub fn as_i32(&self) -> Option<&[i32]> {
        match &self.data {
            ArrayData::I32(v) => Some(v),
            _ => None,
        }
    }
}

/// Arrays by name.
pub type Arrays = BTreeMap<String, Array>;

/// Read every array of a safetensors file (F32, I32 or U8 only).
pub fn read_arrays(path: &Path) -> Result<Arrays> {
    let (mut file, header) = stfile::read_header(path)?;
    let mut out = Arrays::new();
    for e in header.entries.values() {
        let bytes = stfile::read_entry(&mut file, path, e)?;
        out.insert(e.name.clone(), entry_array(path, e, bytes)?);
    }
    Ok(out)
}

/// [`read_arrays`] of a whole file held in memory (`path` only names it in
/// errors): the same checks and messages, no file system access.
pub fn arrays_from_bytes(path: &Path, bytes: &[u8]) -> Result<Arrays> {
    let header = stfile::header_from_bytes(path, bytes)?;
    let mut out = Arrays::new();
    for e in header.entries.values() {
        let data = bytes[e.start as usize..e.end as usize].to_vec();
        out.insert(e.name.clone(), entry_array(path, e, data)?);
    }
    Ok(out)
}

/// The array of entry `e` from its stored `bytes`.
fn entry_array(path: &Path, e: &stfile::Entry, bytes: Vec<u8>) -> Result<Array> {
    let data = match e.dtype.as_str() {
        "F32" => ArrayData::F32(
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        "I32" => ArrayData::I32(
            bytes
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        "U8" => ArrayData::U8(bytes),
        other => {
            return Err(Error::Tensor {
                file: path.display().to_string(),
                name: e.name.clone(),
                message: format!("dtype {other}; input/output arrays are F32, I32 or U8"),
            })
        }
    };
    Ok(Array {
        shape: e.shape.clone(),
        data,
    })
}

/// Write arrays atomically (in name order).
pub fn write_arrays(
    path: &Path,
    arrays: &Arrays,
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    for (name, a) in arrays {
        let n: usize = a.shape.iter().product();
        if n != a.data.len() {
            return Err(Error::Internal(format!(
                "array `{name}`: {} values for shape {:?}",
                a.data.len(),
                a.shape
            )));
        }
    }
    let blobs: Vec<Blob> = arrays
        .iter()
        .map(|(name, a)| Blob {
            name,
            dtype: a.data.dtype(),
            shape: a.shape.clone(),
            bytes: a.data.to_bytes(),
        })
        .collect();
    stfile::write_blobs(path, metadata, &blobs)
}
