//! Atomic file replacement and the temporaries it leaves behind when a process is killed.
//!
//! This module owns the naming of temporary files (`<final name>.tmp-<pid>`, beside the final
//! path, so that the rename stays on one file system), [`commit`] (fsync the temporary, rename it
//! onto the final path, fsync the directory) and [`remove_stale_temporaries`]: a run killed
//! with `kill -9` or by the OOM killer cannot delete its temporary, so the next writer of the
//! same final path removes the temporaries whose process no longer exists and reports them.
//! Temporaries of a process that is still running are left alone (a concurrent writer).
//! [`write_with`] / [`write_bytes`] put the three together for one file: every small file the
//! library writes whole (summaries, JSON, PNGs, rewritten logs) goes through them.
use std::ffi::OsString;
use std::io;
use std::path::{Path, PathBuf};

/// The directory of `path` (`.` for a bare file name).
fn dir_of(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// `<final name>.tmp-<pid>` beside `final_path`, for this process.
pub fn temp_path(final_path: &Path) -> io::Result<PathBuf> {
    let name = final_path.file_name().ok_or_else(|| {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("{} has no file name", final_path.display()),
        )
    })?;
    let mut tmp: OsString = name.to_os_string();
    tmp.push(format!(".tmp-{}", std::process::id()));
    Ok(dir_of(final_path).join(tmp))
}

/// The pid of a temporary of `final_name` named `entry` (`<final_name>.tmp-<pid>`).
fn temp_pid(final_name: &str, entry: &str) -> Option<u32> {
    entry
        .strip_prefix(final_name)?
        .strip_prefix(".tmp-")?
        .parse()
        .ok()
}

/// Whether process `pid` exists (Linux: `/proc/<pid>`; elsewhere every process is assumed
/// alive, so nothing is removed).
fn process_exists(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        true
    }
}

/// Removes the temporaries `<final name>.tmp-<pid>` beside `final_path` whose process no longer
/// exists (left by a killed run) and returns their paths. A missing directory is no error.
pub fn remove_stale_temporaries(final_path: &Path) -> io::Result<Vec<PathBuf>> {
    let Some(name) = final_path.file_name().and_then(|n| n.to_str()) else {
        return Ok(Vec::new());
    };
    remove_stale_in(&dir_of(final_path), |entry| temp_pid(name, entry))
}

/// Removes the entries of `dir` (files, or directories with everything in them) that `pid_of`
/// names as the temporary of a process, when that process no longer exists; returns their
/// paths, sorted. A missing directory is no error.
pub fn remove_stale_in(
    dir: &Path,
    pid_of: impl Fn(&str) -> Option<u32>,
) -> io::Result<Vec<PathBuf>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    let me = std::process::id();
    let mut removed = Vec::new();
    for entry in entries {
        let entry = entry?;
        let file_name = entry.file_name();
        let Some(pid) = file_name.to_str().and_then(&pid_of) else {
            continue;
        };
        if pid == me || process_exists(pid) {
            continue;
        }
        let path = entry.path();
        // A symlink (a half-made `last` link) is removed as a file, never followed.
        let is_dir = entry.file_type().map(|t| t.is_dir()).unwrap_or(false);
        let r = if is_dir {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        match r {
            Ok(()) => removed.push(path),
            Err(e) if e.kind() == io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
    }
    removed.sort();
    Ok(removed)
}

/// Makes a closed temporary file final: fsync it, rename it onto `final_path` (replacing it),
/// fsync the directory (skipped where the file system cannot fsync a directory).
pub fn commit(tmp_path: &Path, final_path: &Path) -> io::Result<()> {
    std::fs::File::open(tmp_path)?.sync_all()?;
    std::fs::rename(tmp_path, final_path)?;
    match std::fs::File::open(dir_of(final_path)).and_then(|d| d.sync_all()) {
        Err(e)
            if !matches!(
                e.kind(),
                io::ErrorKind::InvalidInput | io::ErrorKind::Unsupported
            ) =>
        {
            Err(e)
        }
        _ => Ok(()),
    }
}

/// Writes `path` so that it appears complete or not at all: the stale temporaries of killed
/// runs beside it are removed, `write` fills a buffered temporary (`<name>.tmp-<pid>`), which is
/// flushed and [`commit`]ted. On any error the temporary is removed and `path` is untouched.
/// `io_err` turns the helper's own I/O errors into the caller's error type.
pub fn write_with<E>(
    path: &Path,
    write: impl FnOnce(&mut io::BufWriter<std::fs::File>) -> Result<(), E>,
    io_err: impl Fn(io::Error) -> E,
) -> Result<(), E> {
    remove_stale_temporaries(path).map_err(&io_err)?;
    let tmp = temp_path(path).map_err(&io_err)?;
    let result = (|| {
        let mut w = io::BufWriter::new(std::fs::File::create(&tmp).map_err(&io_err)?);
        write(&mut w)?;
        w.into_inner()
            .map_err(|e| io_err(e.into_error()))?
            .sync_all()
            .map_err(&io_err)?;
        commit(&tmp, path).map_err(&io_err)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// [`write_with`] for bytes already in memory.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_with(path, |w| io::Write::write_all(w, bytes), |e| e)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pid no process has: above the kernel's pid_max (at most 2^22).
    const DEAD: u32 = 4_194_304 + 17;

    #[test]
    fn temporaries_of_dead_processes_are_removed_and_others_kept() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("demo.hdf5");
        let names = [
            format!("demo.hdf5.tmp-{DEAD}"), // killed run: removed
            format!("demo.hdf5.tmp-{}", std::process::id()), // this process: kept
            "demo.hdf5.tmp-1".to_string(),   // init, alive: kept
            format!("other.hdf5.tmp-{DEAD}"), // another output: kept
            format!("demo.hdf5.tmp-{DEAD}x"), // not a pid: kept
            "demo.hdf5".to_string(),         // the output itself: kept
        ];
        for n in &names {
            std::fs::write(dir.path().join(n), b"x").unwrap();
        }
        let removed = remove_stale_temporaries(&out).unwrap();
        if cfg!(target_os = "linux") {
            assert_eq!(removed, [dir.path().join(&names[0])]);
        } else {
            assert!(removed.is_empty());
        }
        for n in &names[1..] {
            assert!(dir.path().join(n).exists(), "{n} was removed");
        }
        assert!(remove_stale_temporaries(&dir.path().join("none/x.hdf5"))
            .unwrap()
            .is_empty());
    }

    #[test]
    fn stale_temporary_directories_go_with_their_contents() {
        let dir = tempfile::tempdir().unwrap();
        let stale = dir.path().join(format!(".tmp-step_1-{DEAD}"));
        std::fs::create_dir_all(stale.join("inner")).unwrap();
        std::fs::write(stale.join("inner/w.safetensors"), b"x").unwrap();
        let keep = dir.path().join(".tmp-step_2-1");
        std::fs::create_dir_all(&keep).unwrap();
        let pid_of = |n: &str| n.rsplit_once('-').and_then(|(_, p)| p.parse().ok());
        let removed = remove_stale_in(dir.path(), pid_of).unwrap();
        if cfg!(target_os = "linux") {
            assert_eq!(removed, std::slice::from_ref(&stale));
            assert!(!stale.exists());
        }
        assert!(keep.exists());
    }

    #[test]
    fn write_bytes_replaces_the_file_and_clears_stale_temporaries() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("summary.json");
        let stale = dir.path().join(format!("summary.json.tmp-{DEAD}"));
        std::fs::write(&stale, b"half").unwrap();
        std::fs::write(&out, b"old").unwrap();
        write_bytes(&out, b"new").unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"new");
        if cfg!(target_os = "linux") {
            assert!(!stale.exists(), "the killed run's temporary is removed");
        }
        assert!(!temp_path(&out).unwrap().exists());
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("metrics.jsonl");
        std::fs::write(&out, b"old").unwrap();
        let err = write_with(
            &out,
            |w| {
                io::Write::write_all(w, b"partial")?;
                Err(io::Error::other("encoder failed"))
            },
            |e| e,
        )
        .expect_err("the writer's error is returned");
        assert_eq!(err.to_string(), "encoder failed");
        assert_eq!(std::fs::read(&out).unwrap(), b"old");
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "only the old file is left");
    }

    #[test]
    fn commit_replaces_the_final_file() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("x.json");
        std::fs::write(&out, b"old").unwrap();
        let tmp = temp_path(&out).unwrap();
        assert_eq!(tmp.parent(), Some(dir.path()));
        std::fs::write(&tmp, b"new").unwrap();
        commit(&tmp, &out).unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"new");
        assert!(!tmp.exists());
        assert!(
            commit(&tmp, &out).is_err(),
            "a missing temporary is an error"
        );
    }
}
