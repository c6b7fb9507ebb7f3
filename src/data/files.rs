//! Which files a job reads and which it writes: input collection (files and directories
//! searched recursively), the naming of label files (`X.hdf5` → `DIR/X.labels.hdf5`), the
//! refusal of two inputs that would write the same output, and the `source_pose_hash` that
//! ties a label file to the poses it was computed from. Shared by `fram-label` (LIBERO and
//! MCAP) and the training data loader, which checks that labels match their demo file.
use std::path::{Path, PathBuf};

/// What can go wrong collecting inputs.
#[derive(Debug, thiserror::Error)]
pub enum FilesError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("no {kind} found in {paths}")]
    NoInputs { kind: &'static str, paths: String },
    #[error("{a} and {b} would both write {out}: label them into different --out directories")]
    Collision { a: String, b: String, out: String },
}

/// Expand files and directories (recursively) into the sorted list of LIBERO demo files to
/// label: `*.hdf5` except our own `*.labels.hdf5`. Explicit files are taken as they are.
pub fn collect_inputs(paths: &[PathBuf]) -> Result<Vec<PathBuf>, FilesError> {
    collect_files(paths, &is_demo_file, "LIBERO .hdf5 files")
}

/// Expand files and directories (recursively, keeping the files `keep` accepts) into a sorted
/// list; explicit files are taken as they are (a missing one is reported when it is opened).
/// `kind` names the files in the error when there are none.
pub fn collect_files(
    paths: &[PathBuf],
    keep: &dyn Fn(&Path) -> bool,
    kind: &'static str,
) -> Result<Vec<PathBuf>, FilesError> {
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| FilesError::Io { path, source }
    };
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut stack = vec![p.clone()];
            while let Some(d) = stack.pop() {
                for entry in std::fs::read_dir(&d).map_err(io(&d))? {
                    let path = entry.map_err(io(&d))?.path();
                    if path.is_dir() {
                        stack.push(path);
                    } else if keep(&path) {
                        out.push(path);
                    }
                }
            }
        } else {
            out.push(p.clone());
        }
    }
    out.sort();
    out.dedup();
    if out.is_empty() {
        let list: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
        return Err(FilesError::NoInputs {
            kind,
            paths: list.join(", "),
        });
    }
    Ok(out)
}

fn is_demo_file(p: &Path) -> bool {
    let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
    name.ends_with(".hdf5") && !name.ends_with(".labels.hdf5")
}

/// `DIR/X.labels.hdf5` for input `X.hdf5`.
pub fn output_path(out_dir: &Path, input: &Path) -> PathBuf {
    let stem = input
        .file_name()
        .and_then(|n| n.to_str())
        .map(|n| n.strip_suffix(".hdf5").unwrap_or(n))
        .unwrap_or("labels");
    out_dir.join(format!("{stem}.labels.hdf5"))
}

/// Refuse runs where two inputs map to the same label file in `out_dir`.
pub fn check_collisions(inputs: &[PathBuf], out_dir: &Path) -> Result<(), FilesError> {
    check_collisions_by(inputs, &|i| output_path(out_dir, i))
}

/// Refuse runs where two inputs map to the same output file under `output_of`.
pub fn check_collisions_by(
    inputs: &[PathBuf],
    output_of: &dyn Fn(&Path) -> PathBuf,
) -> Result<(), FilesError> {
    let mut seen = std::collections::HashMap::new();
    for i in inputs {
        let o = output_of(i);
        if let Some(prev) = seen.insert(o.clone(), i.clone()) {
            return Err(FilesError::Collision {
                a: prev.display().to_string(),
                b: i.display().to_string(),
                out: o.display().to_string(),
            });
        }
    }
    Ok(())
}

/// FNV-1a 64 over the little-endian bytes of per-demo hashes, in demo order: a label file's
/// `source_pose_hash` (LIBERO and robot demo files alike).
pub fn combine_hashes(hashes: &[u64]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for x in hashes {
        for b in x.to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}
