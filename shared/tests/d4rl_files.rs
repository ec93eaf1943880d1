//! Reading D4RL-layout files that are not what they should be: each case fails with an error that
//! names the file and the offending key, and good variants (float64, integer flags, no timeouts)
//! are accepted.

#![allow(clippy::unwrap_used)] // fixture helpers: a failed unwrap is a failed test

use std::path::{Path, PathBuf};

use hdmi_shared::{D4rlDataset, Error};

const N: usize = 20;

/// Writes a file with the given keys; each key is (name, shape, f64 values or flags).
enum Key {
    F32(&'static str, Vec<usize>),
    F64(&'static str, Vec<usize>),
    Bool(&'static str),
    I8(&'static str),
}

fn write(dir: &Path, name: &str, keys: &[Key]) -> PathBuf {
    let path = dir.join(name);
    let file = hdf5::File::create(&path).unwrap();
    file.create_group("infos").unwrap();
    for key in keys {
        match key {
            Key::F32(k, shape) => {
                let n: usize = shape.iter().product();
                let data: Vec<f32> = (0..n).map(|i| i as f32 * 0.01).collect();
                file.new_dataset::<f32>()
                    .shape(shape.clone())
                    .create(*k)
                    .unwrap()
                    .write_raw(&data)
                    .unwrap();
            }
            Key::F64(k, shape) => {
                let n: usize = shape.iter().product();
                let data: Vec<f64> = (0..n).map(|i| i as f64 * 0.01).collect();
                file.new_dataset::<f64>()
                    .shape(shape.clone())
                    .create(*k)
                    .unwrap()
                    .write_raw(&data)
                    .unwrap();
            }
            Key::Bool(k) => {
                let data: Vec<bool> = (0..N).map(|i| i % 5 == 4).collect();
                file.new_dataset::<bool>().shape([N]).create(*k).unwrap().write_raw(&data).unwrap();
            }
            Key::I8(k) => {
                let data: Vec<i8> = (0..N).map(|i| i8::from(i % 5 == 4)).collect();
                file.new_dataset::<i8>().shape([N]).create(*k).unwrap().write_raw(&data).unwrap();
            }
        }
    }
    path
}

fn good_keys() -> Vec<Key> {
    vec![
        Key::F32("observations", vec![N, 4]),
        Key::F32("actions", vec![N, 2]),
        Key::F32("rewards", vec![N]),
        Key::Bool("terminals"),
        Key::Bool("timeouts"),
        Key::F32("infos/goal", vec![N, 2]),
        Key::F32("infos/qpos", vec![N, 2]),
        Key::F32("infos/qvel", vec![N, 2]),
    ]
}

fn without(name: &str) -> Vec<Key> {
    good_keys().into_iter().filter(|k| key_name(k) != name).collect()
}

fn key_name(k: &Key) -> &'static str {
    match k {
        Key::F32(n, _) | Key::F64(n, _) | Key::Bool(n) | Key::I8(n) => n,
    }
}

fn replace(name: &str, with: Key) -> Vec<Key> {
    let mut keys = without(name);
    keys.push(with);
    keys
}

#[test]
fn a_good_file_reads_with_all_eight_keys() {
    let dir = tempfile::tempdir().unwrap();
    let d = D4rlDataset::read_hdf5(&write(dir.path(), "good.hdf5", &good_keys())).unwrap();
    assert_eq!(d.len(), N);
    assert_eq!(d.keys().len(), 8);
    assert_eq!(d.timeouts.as_ref().unwrap().iter().filter(|&&t| t).count(), 4);
}

#[test]
fn each_missing_required_key_is_named() {
    let dir = tempfile::tempdir().unwrap();
    for key in ["observations", "actions", "rewards", "terminals"] {
        let err =
            D4rlDataset::read_hdf5(&write(dir.path(), &format!("no-{key}.hdf5"), &without(key)))
                .unwrap_err();
        assert!(matches!(&err, Error::MissingKey { key: k, .. } if k == key), "{key}: {err}");
        assert!(err.to_string().contains(&format!("missing key `{key}`")), "{err}");
        assert!(err.to_string().contains(&format!("no-{key}.hdf5")), "{err}");
    }
}

#[test]
fn optional_keys_may_be_absent() {
    let dir = tempfile::tempdir().unwrap();
    let keys: Vec<Key> = good_keys()
        .into_iter()
        .filter(|k| !key_name(k).starts_with("infos") && key_name(k) != "timeouts")
        .collect();
    let d = D4rlDataset::read_hdf5(&write(dir.path(), "v0.hdf5", &keys)).unwrap();
    assert!(d.timeouts.is_none() && d.goals.is_none() && d.qpos.is_none());
}

#[test]
fn wrong_shapes_are_named() {
    let dir = tempfile::tempdir().unwrap();
    for (key, shape) in [
        ("observations", vec![N]),
        ("actions", vec![N - 1, 2]),
        ("rewards", vec![N, 3]),
        ("infos/goal", vec![N + 1, 2]),
        ("infos/qpos", vec![N, 2, 1]),
    ] {
        let path = write(dir.path(), "shape.hdf5", &replace(key, Key::F32(key, shape.clone())));
        let err = D4rlDataset::read_hdf5(&path).unwrap_err();
        assert!(
            matches!(&err, Error::BadShape { key: k, found, .. } if k == key && *found == shape),
            "{key}: {err}"
        );
    }
}

#[test]
fn wrong_dtypes_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let path =
        write(dir.path(), "dtype.hdf5", &replace("terminals", Key::F32("terminals", vec![N])));
    let err = D4rlDataset::read_hdf5(&path).unwrap_err();
    assert!(matches!(&err, Error::BadDtype { key, .. } if key == "terminals"), "{err}");
    let path = write(dir.path(), "dtype2.hdf5", &replace("actions", Key::Bool("actions")));
    let err = D4rlDataset::read_hdf5(&path).unwrap_err();
    // A 1-D bool `actions` is wrong in shape before dtype.
    assert!(err.to_string().contains("`actions`"), "{err}");
}

#[test]
fn float64_values_and_integer_flags_are_accepted() {
    let dir = tempfile::tempdir().unwrap();
    let mut keys = replace("observations", Key::F64("observations", vec![N, 4]));
    keys.retain(|k| key_name(k) != "timeouts");
    keys.push(Key::I8("timeouts"));
    let d = D4rlDataset::read_hdf5(&write(dir.path(), "f64.hdf5", &keys)).unwrap();
    assert!((d.observations.row(3)[1] - 0.13).abs() < 1e-6);
    assert_eq!(d.timeouts.unwrap().iter().filter(|&&t| t).count(), 4);
}

#[test]
fn a_truncated_file_is_an_hdf5_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    // A real generated-size file so that the data lies well past the metadata.
    let mut d = D4rlDataset::read_hdf5(&write(dir.path(), "src.hdf5", &good_keys())).unwrap();
    let big = 50_000;
    d.observations.data = (0..big * 4).map(|i| (i as f32).sin()).collect();
    d.actions.data = (0..big * 2).map(|i| (i as f32).cos()).collect();
    d.rewards = vec![0.5; big];
    d.terminals = vec![false; big];
    d.timeouts = Some(vec![false; big]);
    d.goals = None;
    d.qpos = None;
    d.qvel = None;
    let path = dir.path().join("truncated.hdf5");
    d.write_hdf5(&path).unwrap();
    let len = std::fs::metadata(&path).unwrap().len();
    for keep in [len / 2, len - 100, 2048] {
        let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        f.set_len(keep).unwrap();
        let err = D4rlDataset::read_hdf5(&path).unwrap_err();
        assert!(matches!(err, Error::Hdf5 { .. }), "kept {keep} of {len} bytes: {err}");
        assert!(err.to_string().contains("truncated.hdf5"), "{err}");
    }
}

#[test]
fn a_file_that_is_not_hdf5_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("notes.hdf5");
    std::fs::write(&path, "observations,actions\n1,2\n").unwrap();
    let err = D4rlDataset::read_hdf5(&path).unwrap_err();
    assert!(matches!(err, Error::NotHdf5 { .. }), "{err}");
    assert!(err.to_string().contains("is not an HDF5 file"), "{err}");
    let empty = dir.path().join("empty.hdf5");
    std::fs::write(&empty, "").unwrap();
    assert!(matches!(D4rlDataset::read_hdf5(&empty).unwrap_err(), Error::NotHdf5 { .. }));
    let missing = D4rlDataset::read_hdf5(&dir.path().join("absent.hdf5")).unwrap_err();
    assert!(matches!(missing, Error::Io { .. }), "{missing}");
}

#[test]
fn non_finite_observations_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut d = D4rlDataset::read_hdf5(&write(dir.path(), "ok.hdf5", &good_keys())).unwrap();
    d.observations.data[4 * 7 + 2] = f32::NAN;
    let path = dir.path().join("nan.hdf5");
    d.write_hdf5(&path).unwrap();
    let err = D4rlDataset::read_hdf5(&path).unwrap_err().to_string();
    assert!(err.contains("`observations`") && err.contains("row 7"), "{err}");
}
