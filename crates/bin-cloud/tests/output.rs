//! The shared output writer: staged writes, no link followed, regular files only, all or none.

#![allow(clippy::unwrap_used)]
use bin_cloud::output::{check_destination, write_output, OutputError, Outputs};

#[test]
fn writes_replace_regular_files_and_leave_no_staging_behind() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.json");
    write_output(&p, b"one").unwrap();
    write_output(&p, b"two").unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), b"two");
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["a.json"]);
}

#[cfg(unix)]
#[test]
fn links_fifos_devices_and_folders_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("target");
    std::fs::write(&target, b"keep").unwrap();
    let link = dir.path().join("link.json");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let err = write_output(&link, b"x").unwrap_err();
    assert!(
        matches!(
            err,
            OutputError::NotRegular {
                what: "a symbolic link",
                ..
            }
        ),
        "{err}"
    );
    assert_eq!(std::fs::read(&target).unwrap(), b"keep");
    // A dangling link too (writing through it would create its target).
    let dangling = dir.path().join("dangling.json");
    std::os::unix::fs::symlink(dir.path().join("nowhere"), &dangling).unwrap();
    assert!(write_output(&dangling, b"x").is_err());
    assert!(!dir.path().join("nowhere").exists());
    assert!(matches!(
        check_destination(std::path::Path::new("/dev/null")),
        Err(OutputError::NotRegular {
            what: "a device",
            ..
        })
    ));
    assert!(matches!(
        write_output(dir.path(), b"x"),
        Err(OutputError::NotRegular {
            what: "a folder",
            ..
        })
    ));
    let fifo = dir.path().join("fifo");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    if made.is_ok_and(|s| s.success()) {
        assert!(matches!(
            write_output(&fifo, b"x"),
            Err(OutputError::NotRegular { what: "a FIFO", .. })
        ));
    }
}

/// Staged outputs move into place only on commit; dropped uncommitted, nothing changes.
#[test]
fn outputs_are_all_or_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.txt"), dir.path().join("b.txt"));
    std::fs::write(&a, b"old a").unwrap();
    {
        let mut out = Outputs::new();
        out.stage_bytes(&a, b"new a").unwrap();
        // The second output's folder is missing: the command fails here.
        assert!(out.stage_path(&dir.path().join("missing/b.txt")).is_err());
    }
    assert_eq!(std::fs::read(&a).unwrap(), b"old a");
    let mut out = Outputs::new();
    out.stage_bytes(&a, b"new a").unwrap();
    out.stage_bytes(&b, b"new b").unwrap();
    assert!(matches!(out.stage_path(&a), Err(OutputError::Duplicate(_))));
    out.commit().unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), b"new a");
    assert_eq!(std::fs::read(&b).unwrap(), b"new b");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
}
