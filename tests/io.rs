//! Output files are written atomically: a reader sees the old file or the whole new one.

use gctnet::io::{read_npz, write_atomically, write_file, write_npz, Array, ArrayData};

fn leftovers(dir: &std::path::Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect()
}

#[test]
fn a_failed_write_leaves_the_old_file_and_no_temporary() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("result.json");
    write_file(&path, b"old").unwrap();
    let err = write_atomically(&path, |w| {
        use std::io::Write;
        w.write_all(b"half of a new ").unwrap();
        Err::<(), _>(
            gctnet::io::read_npz(dir.path().join("missing.npz"))
                .map(|_| ())
                .unwrap_err(),
        )
    })
    .unwrap_err();
    assert!(err.to_string().contains("missing.npz"), "{err}");
    assert_eq!(std::fs::read(&path).unwrap(), b"old");
    assert!(
        leftovers(dir.path()).is_empty(),
        "{:?}",
        leftovers(dir.path())
    );
}

#[test]
fn a_written_archive_reads_back_and_replaces_the_old_one() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.npz");
    write_file(&path, b"not an archive").unwrap();
    let a = Array {
        shape: vec![2, 2],
        data: ArrayData::F64(vec![1.0, 2.0, 3.0, 4.0]),
    };
    write_npz(&path, &[("x".to_string(), a.clone())]).unwrap();
    let back = read_npz(&path).unwrap();
    assert_eq!(back.len(), 1);
    assert_eq!(back[0].0, "x");
    assert_eq!(back[0].1.shape, a.shape);
    assert_eq!(back[0].1.to_f64(), a.to_f64());
    assert!(leftovers(dir.path()).is_empty());
}
