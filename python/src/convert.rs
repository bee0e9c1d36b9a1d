//! Python objects <-> the engine's arrays and msgpack messages.
//!
//! In: a numpy array of any layout is made C-contiguous by numpy
//! (`asarray(order="C")`) and read as (dtype, shape, bytes). For
//! `ewam.infer`'s arrays files, float64 and float16 become float32, other
//! integers int32 (in range), bool uint8; any other dtype is an error naming
//! the array. For `Policy`'s observations the array travels as
//! msgpack-numpy exactly as openpi's client packs it, and the server's own
//! checks convert or refuse it (`serve::wire`). Out: numpy arrays that own
//! their data (copied from the engine's buffers; no view into Rust memory).

use std::collections::BTreeMap;

use numpy::{PyArrayMethods, ToPyArray};
use pyo3::prelude::*;
use pyo3::types::{IntoPyDict, PyBool, PyBytes, PyDict, PyFloat, PyInt, PyList, PyString};
use rmpv::Value;

use ewam::files::arrays::{Array, ArrayData, Arrays};
use ewam::models::ewam::call::KvData;

use super::err;

/// One numpy array as C-order bytes.
struct Raw {
    /// numpy's `dtype.str`, e.g. `<f4`.
    dtype: String,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

/// `v` as a C-contiguous numpy array (numpy converts lists and scalars too;
/// `asarray(order="C")`, not `ascontiguousarray`, which makes a 0-d scalar 1-d).
fn raw(v: &Bound<'_, PyAny>) -> PyResult<Raw> {
    let np = v.py().import("numpy")?;
    let kwargs = [("order", "C")].into_py_dict(v.py())?;
    let a = np.getattr("asarray")?.call((v,), Some(&kwargs))?;
    let dtype: String = a.getattr("dtype")?.getattr("str")?.extract()?;
    let shape: Vec<usize> = a.getattr("shape")?.extract()?;
    let bytes = a.call_method0("tobytes")?;
    let bytes = bytes.cast::<PyBytes>()?.as_bytes().to_vec();
    Ok(Raw {
        dtype,
        shape,
        bytes,
    })
}

/// A camera image: `uint8 [H, W, 3]` (any layout) as (height, width, bytes).
pub fn raw_image(v: &Bound<'_, PyAny>, what: &str) -> PyResult<(usize, usize, Vec<u8>)> {
    let r = raw(v)?;
    match (r.dtype.as_str(), r.shape.as_slice()) {
        ("|u1", &[h, w, 3]) => Ok((h, w, r.bytes)),
        (dt, shape) => Err(err(format!(
            "{what}: a {dt} array of shape {shape:?}, expected uint8 [H, W, 3]"
        ))),
    }
}

fn words<const N: usize>(b: &[u8]) -> impl Iterator<Item = [u8; N]> + '_ {
    b.chunks_exact(N).map(|c| c.try_into().expect("chunk of N"))
}

/// A raw array as an arrays-file array (F32, I32 or U8), by the rules above.
fn array_of(name: &str, r: Raw) -> PyResult<Array> {
    let bad = |why: String| err(format!("inputs: array `{name}`: {why}"));
    let int = |v: i64| i32::try_from(v).map_err(|_| bad(format!("{v} does not fit int32")));
    let data = match r.dtype.as_str() {
        "<f4" => ArrayData::F32(words::<4>(&r.bytes).map(f32::from_le_bytes).collect()),
        "<f8" => ArrayData::F32(
            words::<8>(&r.bytes)
                .map(|w| f64::from_le_bytes(w) as f32)
                .collect(),
        ),
        "<f2" => ArrayData::F32(
            words::<2>(&r.bytes)
                .map(|w| half::f16::from_le_bytes(w).to_f32())
                .collect(),
        ),
        "<i4" => ArrayData::I32(words::<4>(&r.bytes).map(i32::from_le_bytes).collect()),
        "<i8" => ArrayData::I32(
            words::<8>(&r.bytes)
                .map(|w| int(i64::from_le_bytes(w)))
                .collect::<PyResult<_>>()?,
        ),
        "<u4" => ArrayData::I32(
            words::<4>(&r.bytes)
                .map(|w| int(u32::from_le_bytes(w) as i64))
                .collect::<PyResult<_>>()?,
        ),
        "<i2" => ArrayData::I32(
            words::<2>(&r.bytes)
                .map(|w| i16::from_le_bytes(w) as i32)
                .collect(),
        ),
        "|i1" => ArrayData::I32(r.bytes.iter().map(|&b| b as i8 as i32).collect()),
        "|u1" | "|b1" => ArrayData::U8(r.bytes),
        other => {
            return Err(bad(format!(
                "dtype {other} (expected float32/float64/float16, an integer type or bool)"
            )))
        }
    };
    Ok(Array {
        shape: r.shape,
        data,
    })
}

/// `ewam.infer`'s input dict as named arrays.
pub fn arrays_of(d: &Bound<'_, PyDict>) -> PyResult<Arrays> {
    let mut out = Arrays::new();
    for (k, v) in d.iter() {
        let name: String = k
            .extract()
            .map_err(|_| err(format!("inputs: key {k} is not a string")))?;
        let array = array_of(&name, raw(&v)?)?;
        out.insert(name, array);
    }
    Ok(out)
}

/// A numpy array (owned by numpy) of `shape` from `v`.
fn ndarray<'py, T: numpy::Element>(
    py: Python<'py>,
    v: &[T],
    shape: &[usize],
) -> PyResult<Bound<'py, PyAny>> {
    Ok(v.to_pyarray(py).reshape(shape.to_vec())?.into_any())
}

/// Named arrays as a dict of numpy arrays.
pub fn dict_of_arrays(py: Python<'_>, arrays: &Arrays) -> PyResult<Py<PyAny>> {
    let d = PyDict::new(py);
    for (name, a) in arrays {
        let v = match &a.data {
            ArrayData::F32(v) => ndarray(py, v, &a.shape)?,
            ArrayData::I32(v) => ndarray(py, v, &a.shape)?,
            ArrayData::U8(v) => ndarray(py, v, &a.shape)?,
        };
        d.set_item(name, v)?;
    }
    Ok(d.into_any().unbind())
}

/// msgpack-numpy's encoding of one array (binary keys, as openpi packs it).
fn nd_value(r: Raw) -> Value {
    let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
    Value::Map(vec![
        (key("__ndarray__"), Value::Boolean(true)),
        (key("data"), Value::Binary(r.bytes)),
        (key("dtype"), Value::String(r.dtype.into())),
        (
            key("shape"),
            Value::Array(r.shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// One observation value as openpi's client would pack it.
fn obs_value(key: &str, v: &Bound<'_, PyAny>) -> PyResult<Value> {
    if v.is_instance_of::<PyBool>() {
        return Ok(Value::Boolean(v.extract()?));
    }
    if v.is_instance_of::<PyInt>() {
        return match v.extract::<i64>() {
            Ok(i) => Ok(Value::from(i)),
            Err(_) => Ok(Value::from(v.extract::<u64>().map_err(|_| {
                err(format!(
                    "observation `{key}`: integer {v} does not fit 64 bits"
                ))
            })?)),
        };
    }
    if v.is_instance_of::<PyFloat>() {
        return Ok(Value::F64(v.extract()?));
    }
    if v.is_instance_of::<PyString>() {
        return Ok(Value::String(v.extract::<String>()?.into()));
    }
    if v.hasattr("__array__")? || v.is_instance_of::<PyList>() {
        return Ok(nd_value(raw(v)?));
    }
    Err(err(format!(
        "observation `{key}`: a {} (expected a numpy array, a number, a bool or a str)",
        v.get_type().name()?
    )))
}

/// An observation dict as the msgpack message a client sends; `seed` is
/// added when the observation has none.
pub fn message_of(obs: &Bound<'_, PyDict>, seed: u64) -> PyResult<Vec<u8>> {
    let mut entries = Vec::with_capacity(obs.len() + 1);
    let mut has_seed = false;
    for (k, v) in obs.iter() {
        let key: String = k
            .extract()
            .map_err(|_| err(format!("observation key {k} is not a string")))?;
        has_seed |= key == "seed";
        entries.push((Value::String(key.clone().into()), obs_value(&key, &v)?));
    }
    if !has_seed && seed != 0 {
        entries.push((Value::String("seed".into()), Value::from(seed)));
    }
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &Value::Map(entries))
        .map_err(|e| err(format!("encoding the observation: {e}")))?;
    Ok(out)
}

/// Decode a message of the server.
pub fn decode(bytes: &[u8]) -> PyResult<Value> {
    rmpv::decode::read_value(&mut &bytes[..])
        .map_err(|e| err(format!("decoding the engine's reply: {e}")))
}

fn key_text(k: &Value) -> Option<String> {
    match k {
        Value::String(s) => s.as_str().map(str::to_string),
        Value::Binary(b) => String::from_utf8(b.clone()).ok(),
        _ => None,
    }
}

/// A msgpack-numpy array map as a numpy array that owns its data.
fn nd_to_py<'py>(py: Python<'py>, m: &BTreeMap<String, &Value>) -> PyResult<Bound<'py, PyAny>> {
    let np = py.import("numpy")?;
    let (Some(Value::Binary(data)), Some(dtype), Some(Value::Array(shape))) = (
        m.get("data"),
        m.get("dtype").and_then(|d| d.as_str()),
        m.get("shape"),
    ) else {
        return Err(err("the engine's reply holds a malformed array"));
    };
    let shape: Vec<u64> = shape.iter().filter_map(Value::as_u64).collect();
    let bytes = PyBytes::new(py, data);
    let a = np.getattr("frombuffer")?.call1((bytes, dtype))?;
    a.call_method1("reshape", (shape,))?.call_method0("copy")
}

/// A decoded message as Python objects: maps as dicts (str keys), arrays
/// of msgpack-numpy as numpy arrays.
pub fn value_to_py(py: Python<'_>, v: &Value) -> PyResult<Py<PyAny>> {
    Ok(match v {
        Value::Nil => py.None(),
        Value::Boolean(b) => PyBool::new(py, *b).to_owned().into_any().unbind(),
        Value::Integer(i) => match (i.as_i64(), i.as_u64()) {
            (Some(x), _) => x.into_pyobject(py)?.into_any().unbind(),
            (None, Some(x)) => x.into_pyobject(py)?.into_any().unbind(),
            _ => py.None(),
        },
        Value::F32(x) => (*x as f64).into_pyobject(py)?.into_any().unbind(),
        Value::F64(x) => x.into_pyobject(py)?.into_any().unbind(),
        Value::String(s) => s
            .as_str()
            .unwrap_or_default()
            .into_pyobject(py)?
            .into_any()
            .unbind(),
        Value::Binary(b) => PyBytes::new(py, b).into_any().unbind(),
        Value::Array(a) => {
            let items = a
                .iter()
                .map(|x| value_to_py(py, x))
                .collect::<PyResult<Vec<_>>>()?;
            PyList::new(py, items)?.into_any().unbind()
        }
        Value::Map(entries) => {
            let m: BTreeMap<String, &Value> = entries
                .iter()
                .filter_map(|(k, v)| key_text(k).map(|k| (k, v)))
                .collect();
            if m.contains_key("__ndarray__") {
                return Ok(nd_to_py(py, &m)?.unbind());
            }
            let d = PyDict::new(py);
            for (k, v) in entries {
                if let Some(k) = key_text(k) {
                    d.set_item(k, value_to_py(py, v)?)?;
                }
            }
            d.into_any().unbind()
        }
        Value::Ext(..) => py.None(),
    })
}

/// Enrichment with NaN where it is undefined.
fn nan(v: Option<f64>) -> f64 {
    v.unwrap_or(f64::NAN)
}

/// One run's routing as arrays: allocation and enrichment `[B, steps,
/// layers, 5]` (NaN where undefined), keys `[B, 5]`, per-block means
/// `[layers, 5]`, the stage tables `[stages, 8]` (allocation, enrichment)
/// and, for a call's run, its actions `[B, chunk, action_dim]`.
fn routing_dict<'py>(
    py: Python<'py>,
    r: &ewam::analysis::routing::Routing,
    stages: &[ewam::analysis::routing::Stage],
    action: Option<(&[f32], [usize; 2])>,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let (b, s, l) = (r.batch, r.steps, r.layers);
    d.set_item("allocation", ndarray(py, &r.allocation, &[b, s, l, 5])?)?;
    let mut e = Vec::with_capacity(r.allocation.len());
    for bi in 0..b {
        for j in 0..s {
            for li in 0..l {
                e.extend(r.enrichment(bi, j, li)[3..].iter().map(|&v| nan(v)));
            }
        }
    }
    d.set_item("enrichment", ndarray(py, &e, &[b, s, l, 5])?)?;
    let keys: Vec<i64> = r.keys.iter().flatten().map(|&k| k as i64).collect();
    d.set_item("keys", ndarray(py, &keys, &[b, 5])?)?;
    let blocks: Vec<f64> = r.blocks().into_iter().flatten().collect();
    d.set_item("blocks", ndarray(py, &blocks, &[l, 5])?)?;
    let a: Vec<f64> = stages
        .iter()
        .flat_map(|st| r.stage_allocation(st))
        .collect();
    let e: Vec<f64> = stages
        .iter()
        .flat_map(|st| r.stage_enrichment(st).map(nan))
        .collect();
    d.set_item("stage_allocation", ndarray(py, &a, &[stages.len(), 8])?)?;
    d.set_item("stage_enrichment", ndarray(py, &e, &[stages.len(), 8])?)?;
    if let Some((v, [chunk, dim])) = action {
        d.set_item("action", ndarray(py, v, &[b, chunk, dim])?)?;
    }
    Ok(d)
}

/// A probe as dicts of arrays: the baseline's routing and actions (the
/// stage tables over `columns`, named by `stage_names`), each query
/// stream's routing under `queries`, the intervened and injected calls',
/// and the captured K/V.
pub fn probe_dict(py: Python<'_>, p: &ewam::analysis::probe::Probe) -> PyResult<Py<PyAny>> {
    use ewam::analysis::routing::COLUMNS;
    let stages = &p.spec.stages;
    let run = |r: &ewam::analysis::probe::Run| {
        routing_dict(
            py,
            &r.routing,
            stages,
            Some((&r.outputs.action, p.chunk_shape)),
        )
    };
    let d = run(&p.baseline)?;
    let names: Vec<&str> = stages.iter().map(|s| s.name.as_str()).collect();
    d.set_item("stage_names", names)?;
    d.set_item("columns", COLUMNS.to_vec())?;
    let streams = PyDict::new(py);
    for st in &p.queries.streams {
        streams.set_item(
            st.query.name(),
            routing_dict(py, &st.routing, stages, None)?,
        )?;
    }
    d.set_item("queries", streams)?;
    if let Some(iv) = &p.intervened {
        d.set_item("intervened", run(iv)?)?;
    }
    if let Some(ij) = &p.injected {
        d.set_item("injected", run(ij)?)?;
    }
    if let Some((kv, _)) = &p.captured {
        d.set_item("captured", kv_dict(py, kv)?)?;
    }
    Ok(d.into_any().unbind())
}

/// Captured K/V as a dict: `kv [blocks, slices, rows, ld]` and its layout.
fn kv_dict<'py>(py: Python<'py>, kv: &KvData) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let slices = if kv.per_step { kv.steps } else { 1 };
    let shape = [kv.capture.blocks(), slices, kv.rows, kv.ld];
    d.set_item("kv", ndarray(py, &kv.data, &shape)?)?;
    d.set_item("source", kv.capture.source.name())?;
    d.set_item("first_block", kv.capture.first_block)?;
    d.set_item("last_block", kv.capture.last_block)?;
    d.set_item("per_step", kv.per_step)?;
    d.set_item("steps", kv.steps)?;
    d.set_item("rows", kv.rows)?;
    d.set_item("ld", kv.ld)?;
    d.set_item("k_offset", kv.k_offset)?;
    Ok(d)
}

/// A dict of [`kv_dict`]'s form as K/V to inject (checked against the
/// model by the call).
pub fn kv_of(d: &Bound<'_, PyDict>) -> PyResult<KvData> {
    use ewam::models::ewam::call::{KvCapture, KvSource};
    let get = |k: &str| -> PyResult<Bound<'_, PyAny>> {
        d.get_item(k)?.ok_or_else(|| {
            err(format!(
                "inject: no `{k}` (pass the `captured` dict of a probe)"
            ))
        })
    };
    let source: String = get("source")?.extract()?;
    let source = KvSource::parse(&source)
        .ok_or_else(|| err(format!("inject: unknown source `{source}`")))?;
    let kv = array_of("kv", raw(&get("kv")?)?)?;
    let ArrayData::F32(data) = kv.data else {
        return Err(err("inject: `kv` is not a float array"));
    };
    Ok(KvData {
        capture: KvCapture {
            source,
            first_block: get("first_block")?.extract()?,
            last_block: get("last_block")?.extract()?,
        },
        per_step: get("per_step")?.extract()?,
        steps: get("steps")?.extract()?,
        rows: get("rows")?.extract()?,
        ld: get("ld")?.extract()?,
        k_offset: get("k_offset")?.extract()?,
        data,
    })
}
