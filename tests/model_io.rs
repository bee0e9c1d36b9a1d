//! Inputs-file validation (each error names the array) and the resolution of
//! optional inputs; outputs/inputs writers round-trip.

mod common;

use ewam::files::arrays::{read_arrays, write_arrays, Array, ArrayData, Arrays};
use ewam::models::ewam::io::{seeded_noise, Inputs};
use ewam::models::ewam::Config;
use ewam::Error;

use common::files::{fixture, scratch};

fn tiny_arrays(case: &str) -> Arrays {
    read_arrays(&fixture(case, "inputs")).unwrap()
}

/// Resolve `arrays` for the tiny model and return the array the error names.
fn err_name(cfg: &Config, arrays: &Arrays) -> String {
    match Inputs::from_arrays(cfg, arrays, 0, "test") {
        Err(Error::Tensor { name, message, .. }) => {
            println!("{name}: {message}");
            name
        }
        Err(e) => panic!("expected a tensor error, got {e}"),
        Ok(_) => panic!("expected an error"),
    }
}

fn set_f32(a: &mut Arrays, name: &str, i: usize, v: f32) {
    match &mut a.get_mut(name).unwrap().data {
        ArrayData::F32(d) => d[i] = v,
        _ => panic!(),
    }
}

#[test]
fn fixture_inputs_resolve() {
    let cfg = Config::tiny();
    let i = Inputs::read(&fixture("tiny-isolated", "inputs"), &cfg, 0).unwrap();
    assert_eq!((i.batch, i.vl_tokens), (2, 9));
    assert_eq!(i.vl_lengths, vec![9, 8]);
    assert!(i.rtc.is_none());
    let r = Inputs::read(&fixture("tiny-rtc-guided", "inputs"), &cfg, 0).unwrap();
    assert_eq!(r.rtc.unwrap().delay, vec![4, 3]);
}

#[test]
fn non_finite_values_name_the_array() {
    let cfg = Config::tiny();
    for (name, v) in [
        ("video.cond_latent", f32::NAN),
        ("vl.hidden", f32::INFINITY),
        ("action.state", f32::NEG_INFINITY),
    ] {
        let mut a = tiny_arrays("tiny-isolated");
        set_f32(&mut a, name, 3, v);
        assert_eq!(err_name(&cfg, &a), name);
    }
}

#[test]
fn vl_lengths_out_of_bounds_are_rejected() {
    let cfg = Config::tiny();
    for bad in [[0, 8], [9, 10], [-1, 3]] {
        let mut a = tiny_arrays("tiny-isolated");
        a.insert("vl.lengths".into(), Array::i32(&[2], bad.to_vec()));
        assert_eq!(err_name(&cfg, &a), "vl.lengths");
    }
}

#[test]
fn bad_mask_values_and_delays_are_rejected() {
    let cfg = Config::tiny();
    let mut a = tiny_arrays("tiny-isolated");
    let mut m = vec![0u8; 18];
    m[5] = 2;
    a.insert("vl.image_mask".into(), Array::u8(&[2, 9], m));
    assert_eq!(err_name(&cfg, &a), "vl.image_mask");

    let mut a = tiny_arrays("tiny-rtc-inpaint");
    a.insert("rtc.delay".into(), Array::i32(&[2], vec![4, 17]));
    assert_eq!(err_name(&cfg, &a), "rtc.delay");
    let mut a = tiny_arrays("tiny-rtc-inpaint");
    a.remove("rtc.delay");
    assert_eq!(err_name(&cfg, &a), "rtc.delay");
}

#[test]
fn wrong_shapes_dtypes_and_batches_name_the_array() {
    let cfg = Config::tiny();
    let mut a = tiny_arrays("tiny-isolated");
    a.insert(
        "video.noise".into(),
        Array::f32(&[2, 4, 2, 4, 5], vec![0.0; 320]),
    );
    assert_eq!(err_name(&cfg, &a), "video.noise");

    let mut a = tiny_arrays("tiny-isolated");
    a.insert("action.state".into(), Array::f32(&[3, 8], vec![0.0; 24])); // batch 3 != 2
    assert_eq!(err_name(&cfg, &a), "action.state");

    let mut a = tiny_arrays("tiny-isolated");
    a.insert("vl.lengths".into(), Array::f32(&[2], vec![9.0, 8.0]));
    assert_eq!(err_name(&cfg, &a), "vl.lengths");

    let mut a = tiny_arrays("tiny-isolated");
    a.insert(
        "vl.hidden".into(),
        Array::f32(&[2, 3, 9, 40], vec![0.0; 2160]),
    ); // 3 source layers
    assert_eq!(err_name(&cfg, &a), "vl.hidden");

    let mut a = tiny_arrays("tiny-isolated");
    a.remove("video.cond_latent");
    assert_eq!(err_name(&cfg, &a), "video.cond_latent");

    let mut a = tiny_arrays("tiny-isolated");
    a.insert("action.nosie".into(), Array::f32(&[1], vec![0.0]));
    assert_eq!(err_name(&cfg, &a), "action.nosie");

    // text.context on a model without cross-attention, and missing with it
    let a = tiny_arrays("tiny-cross");
    assert_eq!(err_name(&cfg, &a), "text.context");
    let mut cross = cfg.clone();
    cross.video.cross_attn = true;
    let mut a = tiny_arrays("tiny-cross");
    a.remove("text.context");
    assert_eq!(err_name(&cross, &a), "text.context");
}

/// Guards decisions 17 and 18: missing optional arrays are filled as the
/// Python oracle does (values from `tools/ewam_ref.py seeded_noise(42, ...)`).
#[test]
fn missing_optional_inputs_are_filled() {
    let cfg = Config::tiny();
    let mut a = tiny_arrays("tiny-isolated");
    for n in [
        "vl.lengths",
        "vl.image_mask",
        "action.state",
        "video.noise",
        "action.noise",
    ] {
        a.remove(n);
    }
    let i = Inputs::from_arrays(&cfg, &a, 42, "test").unwrap();
    assert_eq!(i.vl_lengths, vec![9, 9]);
    assert!(i.vl_image_mask.iter().all(|&m| m == 0));
    assert!(i.state.iter().all(|&s| s == 0.0));
    assert_eq!(&i.video_noise[..3], &[0.41471976, 0.65268123, -0.89188623]);
    assert_eq!(&i.action_noise[..3], &[0.18902345, 0.57402724, -0.32825768]);
    assert_eq!(*i.action_noise.last().unwrap(), -0.8246835);
    assert_eq!((i.video_noise.len(), i.action_noise.len()), (384, 512));

    // Only video.noise given: action noise keeps its place in the stream.
    let mut b = tiny_arrays("tiny-isolated");
    b.remove("action.noise");
    let j = Inputs::from_arrays(&cfg, &b, 42, "test").unwrap();
    assert_eq!(j.action_noise, seeded_noise(&cfg, 2, 42).1);
}

#[test]
fn inputs_and_arrays_round_trip_through_files() {
    let cfg = Config::tiny();
    let dir = scratch("io_round_trip");
    let i = Inputs::read(&fixture("tiny-rtc-inpaint", "inputs"), &cfg, 0).unwrap();
    let p = dir.join("inputs.safetensors");
    i.write(&p, &cfg).unwrap();
    assert_eq!(Inputs::read(&p, &cfg, 99).unwrap(), i);
    // the fixture's arrays come back exactly
    assert_eq!(read_arrays(&p).unwrap(), tiny_arrays("tiny-rtc-inpaint"));

    let s = Inputs::synthetic(&cfg, 4, 6, 1);
    s.write(&p, &cfg).unwrap();
    assert_eq!(Inputs::read(&p, &cfg, 0).unwrap(), s);
    assert_eq!(s.vl_lengths, vec![6, 5, 4, 6]);

    // write_arrays refuses inconsistent arrays and leaves nothing behind
    let mut bad = Arrays::new();
    bad.insert("x".into(), Array::f32(&[3], vec![0.0; 2]));
    let q = dir.join("bad.safetensors");
    assert!(write_arrays(&q, &bad, &Default::default()).is_err());
    assert!(!q.exists());
}
