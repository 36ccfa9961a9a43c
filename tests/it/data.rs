//! User data sets (docs/formats.md, "Data files (`dmc data`, `dmc train --data`)"): safetensors and `.npy`
//! directory round trips, other dtypes, and one test per bad-data case.

use std::collections::HashMap;
use std::path::Path;

use dmc::data::{npy, Dataset};
use dmc::Error;
use safetensors::tensor::{Dtype, TensorView};

fn sample() -> Dataset {
    let n = 6;
    let x: Vec<f32> = (0..n * 3).map(|i| i as f32 * 0.5 - 2.0).collect();
    let mut d = Dataset::new(3, x, vec![0, 1, 2, 0, 1, 2], 3);
    d.label_names = vec!["left".into(), "right".into(), "straight".into()];
    d.ctx = Some((2, 4, (0..n * 8).map(|i| i as f32).collect()));
    d.ctx_mask = Some((0..n * 2).map(|i| i % 3 != 0).collect());
    d.cond = Some((2, (0..n * 2).map(|i| -(i as f32)).collect()));
    d.extra.insert("v0".into(), (vec![n], (0..n).map(|i| i as f32 * 1.5).collect()));
    d.extra.insert("reference".into(), (vec![n, 2, 2], (0..n * 4).map(|i| i as f32 * 0.25).collect()));
    d
}

fn data_err(r: dmc::Result<()>) -> String {
    match r {
        Err(Error::Data(m)) => m,
        other => panic!("expected a data error, got {other:?}"),
    }
}

#[test]
fn safetensors_round_trip() {
    let d = sample();
    d.validate().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.safetensors");
    d.save(&p).unwrap();
    assert_eq!(Dataset::load(&p).unwrap(), d);
    // No temporary file is left beside it.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn npy_directory_round_trip() {
    let d = sample();
    let dir = tempfile::tempdir().unwrap();
    d.save_npy_dir(dir.path().join("d")).unwrap();
    assert!(dir.path().join("d/x.npy").exists() && dir.path().join("d/reference.npy").exists());
    assert_eq!(Dataset::load(dir.path().join("d")).unwrap(), d);
}

#[test]
fn npy_directory_without_meta_infers_k_and_names() {
    let dir = tempfile::tempdir().unwrap();
    let x: Vec<f32> = (0..8).map(|i| i as f32).collect();
    std::fs::write(dir.path().join("x.npy"), npy::encode_f32(&[4, 2], &x)).unwrap();
    // labels as |u1, as numpy writes np.uint8 arrays
    std::fs::write(dir.path().join("labels.npy"), npy::encode(&[4], npy::NpyDtype::U1, &[0, 1, 1, 0]))
        .unwrap();
    let d = Dataset::load(dir.path()).unwrap();
    assert_eq!((d.k, d.dim, d.labels.clone()), (2, 2, vec![0, 1, 1, 0]));
    assert_eq!(d.label_names, vec!["mode 0", "mode 1"]);
    assert!(d.ctx.is_none() && d.extra.is_empty());
}

#[test]
fn single_npy_file_with_sidecars() {
    let dir = tempfile::tempdir().unwrap();
    let x: Vec<f32> = (0..6).map(|i| i as f32).collect();
    std::fs::write(dir.path().join("run.npy"), npy::encode_f32(&[3, 2], &x)).unwrap();
    let p = dir.path().join("run.npy");
    let m = data_err(Dataset::load(&p).map(|_| ()));
    assert!(m.contains("run.labels.npy") && m.contains("run.modes.npy"), "{m}");
    // `dmc sample` writes modes as <i8 in run.modes.npy.
    std::fs::write(dir.path().join("run.modes.npy"), npy::encode_i64(&[3], &[1, 0, 1])).unwrap();
    let d = Dataset::load(&p).unwrap();
    assert_eq!((d.x.clone(), d.labels.clone(), d.k), (x, vec![1, 0, 1], 2));
}

/// Write a safetensors file of (name, dtype, shape, bytes) tensors.
fn write_st(path: &Path, tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)>) {
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(n, dt, sh, b)| (n.to_string(), TensorView::new(*dt, sh.clone(), b).unwrap()))
        .collect();
    let bytes = safetensors::serialize(views, None::<HashMap<String, String>>).unwrap();
    std::fs::write(path, bytes).unwrap();
}

fn f64s(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[test]
fn safetensors_with_other_dtypes() {
    let dir = tempfile::tempdir().unwrap();
    for (dt, labels) in [
        (Dtype::I32, [0i32, 1, 1].iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()),
        (Dtype::U8, vec![0u8, 1, 1]),
        (Dtype::I64, [0i64, 1, 1].iter().flat_map(|x| x.to_le_bytes()).collect()),
    ] {
        let p = dir.path().join("t.safetensors");
        write_st(
            &p,
            vec![
                ("x", Dtype::F64, vec![3, 2], f64s(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])),
                ("labels", dt, vec![3], labels),
            ],
        );
        let d = Dataset::load(&p).unwrap();
        assert_eq!(d.x, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!((d.labels.clone(), d.k), (vec![0, 1, 1], 2), "{dt:?}");
    }
}

#[test]
fn float_or_negative_labels_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.safetensors");
    let x = f64s(&[1.0, 2.0, 3.0, 4.0]);
    write_st(
        &p,
        vec![("x", Dtype::F64, vec![2, 2], x.clone()), ("labels", Dtype::F64, vec![2], f64s(&[0.0, 1.0]))],
    );
    assert!(data_err(Dataset::load(&p).map(|_| ())).contains("integers"));
    let neg = [0i32, -1].iter().flat_map(|x| x.to_le_bytes()).collect();
    write_st(&p, vec![("x", Dtype::F64, vec![2, 2], x), ("labels", Dtype::I32, vec![2], neg)]);
    let m = data_err(Dataset::load(&p).map(|_| ()));
    assert!(m.contains("-1") && m.contains("row 1"), "{m}");
}

#[test]
fn missing_tensor_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.safetensors");
    write_st(&p, vec![("x", Dtype::F64, vec![1, 2], f64s(&[1.0, 2.0]))]);
    let m = data_err(Dataset::load(&p).map(|_| ()));
    assert!(m.contains("labels") && m.contains("t.safetensors"), "{m}");
}

#[test]
fn nan_in_x_names_row_and_column() {
    let mut d = sample();
    d.x[2 * 3 + 1] = f32::NAN;
    let m = data_err(d.validate());
    assert!(m.contains("NaN") && m.contains("row 2") && m.contains("column 1"), "{m}");
    d.x[2 * 3 + 1] = f32::INFINITY;
    assert!(data_err(d.validate()).contains("inf"));
}

#[test]
fn label_out_of_range() {
    let mut d = sample();
    d.labels[4] = 3;
    let m = data_err(d.validate());
    assert!(m.contains("label 3") && m.contains("row 4") && m.contains("0..3"), "{m}");
}

#[test]
fn mismatched_lengths() {
    let mut d = sample();
    d.labels.push(0);
    assert!(data_err(d.validate()).contains("7 rows"));
    let mut d = sample();
    d.ctx.as_mut().unwrap().2.pop();
    assert!(data_err(d.validate()).contains("ctx"));
    let mut d = sample();
    d.ctx_mask.as_mut().unwrap().pop();
    assert!(data_err(d.validate()).contains("ctx_mask"));
    let mut d = sample();
    d.cond.as_mut().unwrap().1.pop();
    assert!(data_err(d.validate()).contains("cond"));
    let mut d = sample();
    d.extra.insert("bad".into(), (vec![5], vec![0.0; 5]));
    assert!(data_err(d.validate()).contains("bad"));
    // In a file: x rows vs labels.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.safetensors");
    let labels = [0i64, 1, 0].iter().flat_map(|x| x.to_le_bytes()).collect();
    write_st(
        &p,
        vec![("x", Dtype::F64, vec![2, 1], f64s(&[1.0, 2.0])), ("labels", Dtype::I64, vec![3], labels)],
    );
    let m = data_err(Dataset::load(&p).map(|_| ()));
    assert!(m.contains("2 rows") && m.contains("3 entries"), "{m}");
}

#[test]
fn dimension_or_mode_count_mismatch() {
    let d = sample();
    d.validate_for(3, 3).unwrap();
    let m = data_err(d.validate_for(2, 3));
    assert!(m.contains("D = 3") && m.contains("D = 2"), "{m}");
    assert!(data_err(d.validate_for(3, 4)).contains("k = 4"));
}

#[test]
fn empty_mode() {
    let mut d = sample();
    d.labels = vec![0, 2, 2, 0, 2, 2];
    // a scene file may miss modes; training data may not
    d.validate().unwrap();
    let m = data_err(d.check_all_modes());
    assert!(m.contains("mode 1") && m.contains("right") && m.contains("no samples"), "{m}");
    let m = data_err(d.validate_for(d.dim, 3));
    assert!(m.contains("mode 1"), "{m}");
}

#[test]
fn fewer_than_two_modes() {
    let d = Dataset::new(1, vec![1.0, 2.0], vec![0, 0], 1);
    assert!(data_err(d.validate()).contains("at least 2 modes"));
}

#[test]
fn split_keeps_every_mode_in_both_parts() {
    let d = Dataset::new(
        1,
        (0..20).map(|i| i as f32).collect(),
        (0..20).map(|i| (i % 10 == 0) as u32).collect(),
        2,
    );
    let (train, held) = d.split(0.2, 3).unwrap();
    assert_eq!(train.mode_counts(), vec![14, 1]);
    assert_eq!(held.mode_counts(), vec![4, 1]);
    assert!(d.split(1.0, 0).is_err());
}

/// `sample()`'s tensors as arrays in memory, by name, with numpy's dtype spellings.
fn sample_arrays(d: &Dataset) -> Vec<(String, npy::NpyArray)> {
    let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let n = d.len();
    let (m, c, ctx) = d.ctx.clone().unwrap();
    let (cc, cond) = d.cond.clone().unwrap();
    let a = |name: &str, descr: &str, shape: Vec<usize>, data: Vec<u8>| {
        (name.to_string(), npy::NpyArray::new(name, descr, shape, data).unwrap())
    };
    let mut arrays = vec![
        a("x", "<f4", vec![n, d.dim], f32s(&d.x)),
        // labels as int32, the mask as bool: the file holds int64 and bool
        a("labels", "<i4", vec![n], d.labels.iter().flat_map(|&l| (l as i32).to_le_bytes()).collect()),
        a("ctx", "<f4", vec![n, m, c], f32s(&ctx)),
        a("ctx_mask", "|b1", vec![n, m], d.ctx_mask.as_ref().unwrap().iter().map(|&b| b as u8).collect()),
        a("cond", "<f4", vec![n, cc], f32s(&cond)),
    ];
    for (name, (shape, v)) in &d.extra {
        arrays.push(a(name, "<f4", shape.clone(), f32s(v)));
    }
    arrays
}

#[test]
fn arrays_read_as_the_file_holding_them() {
    let d = sample();
    let from_file = Dataset::from_safetensors(&d.to_safetensors().unwrap()).unwrap();
    let from_arrays = Dataset::from_arrays(sample_arrays(&d), Some(d.label_names.clone())).unwrap();
    assert_eq!(from_arrays, from_file);
    assert_eq!(from_arrays, d);
    // without label names, k and the names are inferred as for a file without metadata
    let plain = Dataset::from_arrays(sample_arrays(&d), None).unwrap();
    assert_eq!((plain.k, plain.label_names[2].as_str()), (3, "mode 2"));
    // the file readers' checks, naming the array
    let mut bad = sample_arrays(&d);
    bad[1] = ("labels".into(), npy::NpyArray::new("labels", "<f8", vec![6], vec![0; 48]).unwrap());
    assert!(data_err(Dataset::from_arrays(bad, None).map(|_| ())).contains("`labels` has a float dtype"));
    let short: Vec<_> = sample_arrays(&d).into_iter().filter(|(n, _)| n != "x").collect();
    assert!(data_err(Dataset::from_arrays(short, None).map(|_| ())).contains("x [N, D] is missing"));
    let err = npy::NpyArray::new("x", "<f4", vec![2, 3], vec![0; 20]).unwrap_err().to_string();
    assert!(err.contains("x: shape [2, 3] does not fit 20 bytes"), "{err}");
    let err = npy::NpyArray::new("x", "<c8", vec![1], vec![0; 8]).unwrap_err().to_string();
    assert!(err.contains("x: dtype \"<c8\" not supported"), "{err}");
}

#[test]
fn scene_arrays_read_as_the_scene_file() {
    let d = sample();
    let arrays = sample_arrays(&d);
    let get = |name: &str| arrays.iter().find(|(n, _)| n == name).map(|(_, a)| a);
    let (ctx, mask, cond) = (get("ctx").unwrap(), get("ctx_mask").unwrap(), get("cond").unwrap());
    let file = safetensors::serialize(
        [("ctx", ctx, Dtype::F32), ("ctx_mask", mask, Dtype::BOOL), ("cond", cond, Dtype::F32)]
            .map(|(n, a, dt)| (n, TensorView::new(dt, a.shape.clone(), &a.data).unwrap())),
        None::<HashMap<String, String>>,
    )
    .unwrap();
    let want = dmc::sampler::parse_scenes(&file, "scenes.safetensors").unwrap();
    let got = dmc::sampler::scenes_from_arrays(Some(ctx), Some(mask), Some(cond), "context").unwrap();
    assert_eq!(got, want);
    assert_eq!((got.count, got.tokens, got.features), (6, 2, 4));
    let m = dmc::sampler::scenes_from_arrays(Some(ctx), None, None, "context").unwrap_err().to_string();
    assert!(m.contains("context: tensor `ctx_mask` [S, M] is missing"), "{m}");
    let m = dmc::sampler::scenes_from_arrays(None, Some(mask), None, "context").unwrap_err().to_string();
    assert!(m.contains("context: ctx_mask is given without ctx"), "{m}");
}
