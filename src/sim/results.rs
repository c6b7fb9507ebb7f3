//! Evaluation results: what `fram-eval` writes, reads back and reports.
//!
//! Owns the episode log `OUT/episodes.jsonl` ([`EpisodeLog`]: one [`EpisodeRecord`] per line,
//! appended and fsynced as each episode finishes; the torn last line a killed process leaves is
//! dropped), resume ([`pending`]), sharding ([`shard`], [`parse_shard`]), the Wilson score
//! interval ([`wilson`]), the [`Summary`] (per task, per suite, the paper's average over suites,
//! LIBERO-Plus perturbation categories, where the time went) with `summary.json`, `summary.md`
//! ([`write_summary`]) and the plain-text [`table`], and merging the logs of several output
//! directories ([`merge`]).
//!
//! Counting rules:
//! * `success` and `failure` episodes are *counted*: they make up `n` and the rates.
//! * `unavailable` (task assets missing, LIBERO-Plus) is done but never counted; it is shown.
//! * `error` (the episode failed twice) is not counted either and is shown prominently: it means
//!   the evaluation is incomplete. It is *not* done: a re-run retries it, and the later record for
//!   the same key supersedes the error record.
//! * For one key the first done record wins; later records for it are ignored with a warning.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Name of the episode log inside an output directory.
pub const LOG_FILE: &str = "episodes.jsonl";
/// Name of the JSON summary inside an output directory.
pub const SUMMARY_JSON: &str = "summary.json";
/// Name of the Markdown summary inside an output directory.
pub const SUMMARY_MD: &str = "summary.md";
/// z for a two-sided 95% interval.
pub const Z95: f64 = 1.959964;

/// At most this many duplicate/conflict warnings are listed one by one; the rest are counted.
const MAX_DUP_WARNINGS: usize = 20;

/// Errors of this module; each names the file (and line) concerned.
#[derive(Debug, thiserror::Error)]
pub enum ResultsError {
    #[error("{}: cannot {what}: {source}", path.display())]
    Io {
        path: PathBuf,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{}:{line}: {reason}", path.display())]
    Corrupt {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{}: refusing to log episode {key}: {reason}", path.display())]
    BadRecord {
        path: PathBuf,
        key: EpisodeKey,
        reason: String,
    },
    #[error("bad shard {spec:?}: {reason} (expected i/N with 0 <= i < N, e.g. 0/4)")]
    Shard { spec: String, reason: String },
    #[error("{}: already exists; merge writes into a directory without an episode log", path.display())]
    OutputExists { path: PathBuf },
    #[error("merge needs at least one input directory")]
    NoInputs,
    #[error("{}: these results were made with {field} = {old}, this run has {new}; use another --out (or delete the directory) to evaluate with other settings", path.display())]
    OtherRun {
        path: PathBuf,
        field: String,
        old: String,
        new: String,
    },
}

type Result<T, E = ResultsError> = std::result::Result<T, E>;

fn io_err(path: &Path, what: &'static str) -> impl FnOnce(std::io::Error) -> ResultsError {
    let path = path.to_path_buf();
    move |source| ResultsError::Io { path, what, source }
}

/// The run description kept beside the episode log.
pub const RUN_FILE: &str = "run.json";

/// Guards resume against mixing runs: the first run into `out_dir` writes `run` (checkpoint
/// identity and protocol settings, a JSON object) to `run.json`; later runs must match it field
/// by field.
pub fn ensure_same_run(out_dir: &Path, run: &serde_json::Value) -> Result<()> {
    let path = out_dir.join(RUN_FILE);
    match std::fs::read(&path) {
        Ok(bytes) => {
            let old: serde_json::Value =
                serde_json::from_slice(&bytes).map_err(|e| ResultsError::Corrupt {
                    path: path.clone(),
                    line: e.line(),
                    reason: e.to_string(),
                })?;
            if let (Some(new), Some(old)) = (run.as_object(), old.as_object()) {
                for (k, v) in new {
                    let o = old.get(k).cloned().unwrap_or(serde_json::Value::Null);
                    if &o != v {
                        return Err(ResultsError::OtherRun {
                            path,
                            field: k.clone(),
                            old: o.to_string(),
                            new: v.to_string(),
                        });
                    }
                }
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let log = out_dir.join(LOG_FILE);
            if std::fs::metadata(&log).is_ok_and(|m| m.len() > 0) {
                return Err(ResultsError::OtherRun {
                    path: out_dir.to_path_buf(),
                    field: RUN_FILE.into(),
                    old: "(missing: episodes of an unknown run)".into(),
                    new: "this run".into(),
                });
            }
            std::fs::create_dir_all(out_dir).map_err(io_err(out_dir, "create the directory"))?;
            let text = serde_json::to_vec_pretty(run).map_err(|e| ResultsError::Corrupt {
                path: path.clone(),
                line: 0,
                reason: e.to_string(),
            })?;
            write_atomic(&path, &text)
        }
        Err(e) => Err(io_err(&path, "read")(e)),
    }
}

// ---------------------------------------------------------------------------
// Records
// ---------------------------------------------------------------------------

/// Identifies one episode: episode `init_state` of task `task_id` of `suite` starts from the
/// suite's official initial state `init_state`.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct EpisodeKey {
    pub suite: String,
    pub task_id: usize,
    pub init_state: usize,
}

impl fmt::Display for EpisodeKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} task {} init {}",
            self.suite, self.task_id, self.init_state
        )
    }
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// LIBERO's success check passed within the step limit.
    Success,
    /// The step limit was reached without success.
    Failure,
    /// The episode could not be run (worker failures twice); retried on re-run.
    Error,
    /// The task's assets are missing (LIBERO-Plus); never counted as a failure.
    Unavailable,
}

impl Outcome {
    /// Whether a re-run skips the episode (everything but `Error`).
    pub fn is_done(self) -> bool {
        self != Outcome::Error
    }

    /// Whether the episode counts in `n` and the success rates.
    pub fn is_counted(self) -> bool {
        matches!(self, Outcome::Success | Outcome::Failure)
    }

    /// The name used in the log.
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Failure => "failure",
            Outcome::Error => "error",
            Outcome::Unavailable => "unavailable",
        }
    }
}

impl fmt::Display for Outcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One finished episode: one line of `episodes.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub suite: String,
    pub task_id: usize,
    pub task_name: String,
    pub init_state: usize,
    pub outcome: Outcome,
    /// `outcome == success` (kept for readers of the log that only look at this).
    pub success: bool,
    /// Environment steps executed by the policy (the no-op settle steps excluded).
    pub steps: usize,
    /// Wall time of the episode, seconds.
    pub seconds: f64,
    /// How many times the episode was retried after a worker failure.
    #[serde(default)]
    pub retries: u32,
    /// Worker restarts (crash or hang) while this episode was on the worker.
    #[serde(default)]
    pub worker_restarts: u32,
    /// Seconds spent stepping the simulator (physics, no rendering).
    #[serde(default)]
    pub sim_s: f64,
    /// Seconds spent rendering the cameras.
    #[serde(default)]
    pub render_s: f64,
    /// Seconds of policy inference attributed to this episode.
    #[serde(default)]
    pub policy_s: f64,
    /// LIBERO-Plus perturbation category of the task.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub category: Option<String>,
    /// What went wrong (`error`) or what is missing (`unavailable`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

impl EpisodeRecord {
    /// A blank failure record for `key` (filled in as the episode runs).
    pub fn new(key: &EpisodeKey) -> Self {
        Self {
            suite: key.suite.clone(),
            task_id: key.task_id,
            task_name: String::new(),
            init_state: key.init_state,
            outcome: Outcome::Failure,
            success: false,
            steps: 0,
            seconds: 0.0,
            retries: 0,
            worker_restarts: 0,
            sim_s: 0.0,
            render_s: 0.0,
            policy_s: 0.0,
            category: None,
            error: None,
        }
    }

    /// The episode this record is about.
    pub fn key(&self) -> EpisodeKey {
        EpisodeKey {
            suite: self.suite.clone(),
            task_id: self.task_id,
            init_state: self.init_state,
        }
    }

    /// Consistency checks applied when reading and appending: `success` agrees with `outcome`,
    /// times are finite and non-negative.
    pub fn check(&self) -> Result<(), String> {
        if self.success != (self.outcome == Outcome::Success) {
            return Err(format!(
                "success = {} contradicts outcome = {:?}",
                self.success,
                self.outcome.as_str()
            ));
        }
        for (name, v) in [
            ("seconds", self.seconds),
            ("sim_s", self.sim_s),
            ("render_s", self.render_s),
            ("policy_s", self.policy_s),
        ] {
            if !v.is_finite() || v < 0.0 {
                return Err(format!("{name} = {v} is not a finite non-negative time"));
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------
// Reading logs
// ---------------------------------------------------------------------------

/// A log's content as parsed, before de-duplication.
struct Parsed {
    /// (1-based line, record).
    records: Vec<(usize, EpisodeRecord)>,
    /// A torn last line: (byte offset where it starts, its line number, its length).
    torn: Option<(u64, usize, usize)>,
    /// The last line is a complete record but lacks its newline.
    missing_newline: bool,
}

fn parse_line(path: &Path, line_no: usize, bytes: &[u8]) -> Result<EpisodeRecord> {
    let corrupt = |reason: String| ResultsError::Corrupt {
        path: path.to_path_buf(),
        line: line_no,
        reason,
    };
    let rec: EpisodeRecord = serde_json::from_slice(bytes)
        .map_err(|e| corrupt(format!("not an episode record: {e}")))?;
    rec.check().map_err(corrupt)?;
    Ok(rec)
}

fn parse_log(path: &Path, bytes: &[u8]) -> Result<Parsed> {
    let mut records = Vec::new();
    let mut torn = None;
    let mut missing_newline = false;
    let mut start = 0usize;
    let mut line_no = 1usize;
    while start < bytes.len() {
        match bytes[start..].iter().position(|&b| b == b'\n') {
            Some(len) => {
                let line = bytes[start..start + len].trim_ascii();
                if !line.is_empty() {
                    records.push((line_no, parse_line(path, line_no, line)?));
                }
                start += len + 1;
                line_no += 1;
            }
            None => {
                // The last line has no newline: a complete record that lost only its newline
                // is kept, anything else is what a killed writer leaves.
                let line = bytes[start..].trim_ascii();
                match parse_line(path, line_no, line) {
                    Ok(rec) => {
                        records.push((line_no, rec));
                        missing_newline = true;
                    }
                    Err(_) => torn = Some((start as u64, line_no, bytes.len() - start)),
                }
                break;
            }
        }
    }
    Ok(Parsed {
        records,
        torn,
        missing_newline,
    })
}

fn torn_warning(path: &Path, line: usize, len: usize, truncated: bool) -> String {
    format!(
        "{}:{line}: dropped a torn last line ({len} bytes, what an interrupted run leaves){}",
        path.display(),
        if truncated {
            "; the file is cut back to its last complete line"
        } else {
            ""
        }
    )
}

/// Keeps one record per key: the first done one, else the latest error.
#[derive(Default)]
struct Dedup {
    /// key → (index in `out`, where it came from)
    index: HashMap<EpisodeKey, (usize, String)>,
    out: Vec<EpisodeRecord>,
    warnings: Vec<String>,
    /// duplicate/conflict warnings not listed one by one
    suppressed: usize,
    listed: usize,
}

impl Dedup {
    fn add(&mut self, rec: EpisodeRecord, source: String) {
        let key = rec.key();
        match self.index.get_mut(&key) {
            None => {
                self.index.insert(key, (self.out.len(), source));
                self.out.push(rec);
            }
            Some((i, first_source)) => {
                let first = &self.out[*i];
                if first.outcome == Outcome::Error {
                    // A retry of an episode that had ended in an error supersedes it.
                    *first_source = source;
                    self.out[*i] = rec;
                    return;
                }
                let warning = if first.outcome == rec.outcome {
                    format!("{source}: duplicate of {first_source} ({key}), ignored")
                } else {
                    format!(
                        "{source}: {key} is {} here but {} in {first_source}; kept {first_source}",
                        rec.outcome, first.outcome
                    )
                };
                if self.listed < MAX_DUP_WARNINGS {
                    self.listed += 1;
                    self.warnings.push(warning);
                } else {
                    self.suppressed += 1;
                }
            }
        }
    }

    fn finish(mut self) -> (Vec<EpisodeRecord>, Vec<String>) {
        if self.suppressed > 0 {
            self.warnings.push(format!(
                "... and {} more duplicate episode records ignored",
                self.suppressed
            ));
        }
        (self.out, self.warnings)
    }
}

/// Keeps one record per key by the rules of this module (first done record, else the latest
/// error); returns the kept records in first-seen order and a warning per ignored record.
pub fn dedup(records: Vec<EpisodeRecord>) -> (Vec<EpisodeRecord>, Vec<String>) {
    let mut d = Dedup::default();
    for (i, r) in records.into_iter().enumerate() {
        d.add(r, format!("record {}", i + 1));
    }
    d.finish()
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(io_err(path, "read the episode log"))
}

/// Reads an episode log without changing it: records de-duplicated, plus warnings (a torn last
/// line is dropped, not cut off). A line that is not a valid record anywhere else is an error.
pub fn read_log(path: &Path) -> Result<(Vec<EpisodeRecord>, Vec<String>)> {
    let bytes = read_bytes(path)?;
    let parsed = parse_log(path, &bytes)?;
    let mut d = Dedup::default();
    if let Some((_, line, len)) = parsed.torn {
        d.warnings.push(torn_warning(path, line, len, false));
    }
    for (line, rec) in parsed.records {
        d.add(rec, format!("{}:{line}", path.display()));
    }
    Ok(d.finish())
}

// ---------------------------------------------------------------------------
// The log
// ---------------------------------------------------------------------------

/// `OUT/episodes.jsonl`, open for appending.
#[derive(Debug)]
pub struct EpisodeLog {
    path: PathBuf,
    file: File,
    warnings: Vec<String>,
}

impl EpisodeLog {
    /// Creates `out_dir` if needed, opens (or creates) `out_dir/episodes.jsonl` for appending and
    /// returns the records already there (de-duplicated). A torn last line (no newline, not a
    /// valid record) is dropped and cut off the file, so appends stay valid JSON lines; an
    /// invalid line anywhere else is an error naming the file and line. What was dropped or
    /// ignored is in [`EpisodeLog::warnings`].
    pub fn open(out_dir: &Path) -> Result<(EpisodeLog, Vec<EpisodeRecord>)> {
        std::fs::create_dir_all(out_dir).map_err(io_err(out_dir, "create the output directory"))?;
        let path = out_dir.join(LOG_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(&path)
            .map_err(io_err(&path, "open the episode log"))?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes)
            .map_err(io_err(&path, "read the episode log"))?;
        let parsed = parse_log(&path, &bytes)?;

        let mut d = Dedup::default();
        if let Some((offset, line, len)) = parsed.torn {
            file.set_len(offset)
                .and_then(|()| file.sync_data())
                .map_err(io_err(&path, "cut the torn last line off the episode log"))?;
            d.warnings.push(torn_warning(&path, line, len, true));
        }
        if parsed.missing_newline {
            file.write_all(b"\n")
                .and_then(|()| file.sync_data())
                .map_err(io_err(&path, "write to the episode log"))?;
        }
        for (line, rec) in parsed.records {
            d.add(rec, format!("{}:{line}", path.display()));
        }
        let (records, warnings) = d.finish();
        Ok((
            EpisodeLog {
                path,
                file,
                warnings,
            },
            records,
        ))
    }

    /// The log file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What [`EpisodeLog::open`] dropped or ignored (torn last line, duplicate records).
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// Appends one record as one line and forces it to disk before returning.
    pub fn append(&mut self, record: &EpisodeRecord) -> Result<()> {
        record.check().map_err(|reason| ResultsError::BadRecord {
            path: self.path.clone(),
            key: record.key(),
            reason,
        })?;
        let mut line = serde_json::to_string(record).map_err(|e| ResultsError::BadRecord {
            path: self.path.clone(),
            key: record.key(),
            reason: e.to_string(),
        })?;
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|()| self.file.flush())
            .and_then(|()| self.file.sync_data())
            .map_err(io_err(&self.path, "append to the episode log"))
    }
}

// ---------------------------------------------------------------------------
// Resume and shards
// ---------------------------------------------------------------------------

/// The episodes of `all` still to run, in `all`'s order (duplicates once): those without a done
/// record (`success`, `failure`, `unavailable`) in `done`. Episodes that ended in an `error` are
/// run again.
pub fn pending(all: &[EpisodeKey], done: &[EpisodeRecord]) -> Vec<EpisodeKey> {
    let finished: HashSet<EpisodeKey> = done
        .iter()
        .filter(|r| r.outcome.is_done())
        .map(EpisodeRecord::key)
        .collect();
    let mut seen = HashSet::new();
    all.iter()
        .filter(|k| !finished.contains(*k) && seen.insert(*k))
        .cloned()
        .collect()
}

/// Shard `index` of `count`: the keys sorted (and de-duplicated), those at positions
/// `p % count == index`. The shards of one `count` partition `all` whatever its order, with
/// sizes differing by at most one. `count == 0` or `index >= count` gives nothing.
pub fn shard(all: &[EpisodeKey], index: usize, count: usize) -> Vec<EpisodeKey> {
    if count == 0 || index >= count {
        return Vec::new();
    }
    let sorted: BTreeSet<&EpisodeKey> = all.iter().collect();
    sorted
        .into_iter()
        .enumerate()
        .filter(|(p, _)| p % count == index)
        .map(|(_, k)| k.clone())
        .collect()
}

/// Parses `--shard i/N` into `(i, N)`; requires `N >= 1` and `i < N`.
pub fn parse_shard(spec: &str) -> Result<(usize, usize)> {
    let err = |reason: &str| ResultsError::Shard {
        spec: spec.to_string(),
        reason: reason.to_string(),
    };
    let (i, n) = spec.trim().split_once('/').ok_or_else(|| err("no '/'"))?;
    let i: usize = i
        .trim()
        .parse()
        .map_err(|_| err("the index is not a non-negative integer"))?;
    let n: usize = n
        .trim()
        .parse()
        .map_err(|_| err("the count is not a non-negative integer"))?;
    if n == 0 {
        return Err(err("the count must be at least 1"));
    }
    if i >= n {
        return Err(err(
            "the index must be smaller than the count (shards count from 0)",
        ));
    }
    Ok((i, n))
}

// ---------------------------------------------------------------------------
// Statistics
// ---------------------------------------------------------------------------

/// Wilson score interval for `successes` out of `n` at normal quantile `z` (95%: [`Z95`]),
/// clamped to [0, 1]. `n = 0` gives (0, 1); `successes > n` is treated as `n`.
pub fn wilson(successes: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let nf = n as f64;
    let p = successes.min(n) as f64 / nf;
    let z2 = z * z;
    let denom = 1.0 + z2 / nf;
    let centre = (p + z2 / (2.0 * nf)) / denom;
    let half = z / denom * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Aggregates of a set of episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Counted episodes: `success` + `failure`.
    pub n: usize,
    pub successes: usize,
    /// `successes / n`; `None` when nothing was counted.
    pub rate: Option<f64>,
    /// 95% Wilson interval of the rate ((0, 1) when `n = 0`).
    pub ci_low: f64,
    pub ci_high: f64,
    /// Mean policy steps over the counted episodes.
    pub mean_steps: Option<f64>,
    /// Not counted: task assets missing.
    pub unavailable: usize,
    /// Not counted: the episode failed twice; the evaluation is incomplete.
    pub errors: usize,
    /// Episodes retried after a worker failure (whatever their outcome).
    pub retried: usize,
}

#[derive(Debug, Default, Clone, Copy)]
struct Acc {
    n: usize,
    successes: usize,
    steps: f64,
    unavailable: usize,
    errors: usize,
    retried: usize,
}

impl Acc {
    fn add(&mut self, r: &EpisodeRecord) {
        match r.outcome {
            Outcome::Success | Outcome::Failure => {
                self.n += 1;
                self.successes += usize::from(r.outcome == Outcome::Success);
                self.steps += r.steps as f64;
            }
            Outcome::Unavailable => self.unavailable += 1,
            Outcome::Error => self.errors += 1,
        }
        self.retried += usize::from(r.retries > 0);
    }

    fn stats(&self) -> Stats {
        let (ci_low, ci_high) = wilson(self.successes, self.n, Z95);
        let counted = self.n > 0;
        Stats {
            n: self.n,
            successes: self.successes,
            rate: counted.then(|| self.successes as f64 / self.n as f64),
            ci_low,
            ci_high,
            mean_steps: counted.then(|| self.steps / self.n as f64),
            unavailable: self.unavailable,
            errors: self.errors,
            retried: self.retried,
        }
    }
}

/// One task's results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskSummary {
    pub suite: String,
    pub task_id: usize,
    pub task_name: String,
    #[serde(flatten)]
    pub stats: Stats,
}

/// One suite's results, pooled over its episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteSummary {
    pub suite: String,
    /// Tasks with at least one record.
    pub tasks: usize,
    #[serde(flatten)]
    pub stats: Stats,
}

/// The overall figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Average {
    /// Suites with at least one counted episode.
    pub suites: usize,
    /// The paper's "Average": the mean of those suites' success rates.
    pub mean_of_suites: Option<f64>,
    /// All episodes pooled.
    pub pooled: Stats,
}

/// LIBERO-Plus Table II: success per perturbation category and suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CategoryTable {
    /// Column order of [`CategoryRow::by_suite`].
    pub suites: Vec<String>,
    pub rows: Vec<CategoryRow>,
}

/// One perturbation category.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CategoryRow {
    /// The category (records without one are under "uncategorised").
    pub category: String,
    /// Per suite, in [`CategoryTable::suites`] order.
    pub by_suite: Vec<Stats>,
    /// All suites pooled.
    pub all: Stats,
}

/// Where the episodes' wall time went, summed over episodes. Shares are of
/// `max(wall, sim + render + policy)`; `other` is the rest of the wall time (bridge, resets,
/// image transfer, waiting for a batch).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TimeBreakdown {
    pub wall_s: f64,
    pub sim_s: f64,
    pub render_s: f64,
    pub policy_s: f64,
    pub other_s: f64,
    pub sim_share: f64,
    pub render_share: f64,
    pub policy_share: f64,
    pub other_share: f64,
}

/// Everything `fram-eval` reports about a set of episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Distinct episodes with a record.
    pub episodes: usize,
    /// Per task, suites in LIBERO's order (spatial, object, goal, 10, 90, then others by name),
    /// tasks by id.
    pub tasks: Vec<TaskSummary>,
    /// Per suite, same order.
    pub suites: Vec<SuiteSummary>,
    pub average: Average,
    /// Present when some record carries a LIBERO-Plus category.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub categories: Option<CategoryTable>,
    pub time: TimeBreakdown,
}

/// Sort key of a suite: LIBERO's order first, then others by name.
type SuiteKey = (usize, String);

/// A category's accumulators: per suite, and over all suites.
type CategoryAcc = (BTreeMap<SuiteKey, Acc>, Acc);

/// Sort key of a suite name: LIBERO's order first, then others by name.
fn suite_order(name: &str) -> SuiteKey {
    const KNOWN: [&str; 5] = [
        "libero_spatial",
        "libero_object",
        "libero_goal",
        "libero_10",
        "libero_90",
    ];
    let rank = KNOWN.iter().position(|k| *k == name).unwrap_or(KNOWN.len());
    (rank, name.to_string())
}

/// Summarises `records` (de-duplicated first by the rules of this module).
pub fn summarize(records: &[EpisodeRecord]) -> Summary {
    let (records, _) = dedup(records.to_vec());

    let mut tasks: BTreeMap<(SuiteKey, usize), (String, Acc)> = BTreeMap::new();
    let mut suites: BTreeMap<SuiteKey, (BTreeSet<usize>, Acc)> = BTreeMap::new();
    let mut pooled = Acc::default();
    let mut categories: BTreeMap<String, CategoryAcc> = BTreeMap::new();
    let any_category = records.iter().any(|r| r.category.is_some());
    let (mut wall, mut sim, mut render, mut policy) = (0.0, 0.0, 0.0, 0.0);

    for r in &records {
        let so = suite_order(&r.suite);
        let task = tasks
            .entry((so.clone(), r.task_id))
            .or_insert_with(|| (r.task_name.clone(), Acc::default()));
        task.1.add(r);
        let suite = suites.entry(so.clone()).or_default();
        suite.0.insert(r.task_id);
        suite.1.add(r);
        pooled.add(r);
        if any_category {
            let name = r
                .category
                .clone()
                .unwrap_or_else(|| "uncategorised".to_string());
            let row = categories.entry(name).or_default();
            row.0.entry(so).or_default().add(r);
            row.1.add(r);
        }
        wall += r.seconds;
        sim += r.sim_s;
        render += r.render_s;
        policy += r.policy_s;
    }

    let suite_rows: Vec<SuiteSummary> = suites
        .iter()
        .map(|((_, name), (ids, acc))| SuiteSummary {
            suite: name.clone(),
            tasks: ids.len(),
            stats: acc.stats(),
        })
        .collect();
    let rates: Vec<f64> = suite_rows.iter().filter_map(|s| s.stats.rate).collect();
    let average = Average {
        suites: rates.len(),
        mean_of_suites: (!rates.is_empty()).then(|| rates.iter().sum::<f64>() / rates.len() as f64),
        pooled: pooled.stats(),
    };

    let categories = any_category.then(|| CategoryTable {
        suites: suites.keys().map(|(_, n)| n.clone()).collect(),
        rows: categories
            .into_iter()
            .map(|(category, (by, all))| CategoryRow {
                category,
                by_suite: suites
                    .keys()
                    .map(|s| by.get(s).copied().unwrap_or_default().stats())
                    .collect(),
                all: all.stats(),
            })
            .collect(),
    });

    let parts = sim + render + policy;
    let other = (wall - parts).max(0.0);
    let total = f64::max(wall, parts);
    let share = |x: f64| if total > 0.0 { x / total } else { 0.0 };
    let time = TimeBreakdown {
        wall_s: wall,
        sim_s: sim,
        render_s: render,
        policy_s: policy,
        other_s: other,
        sim_share: share(sim),
        render_share: share(render),
        policy_share: share(policy),
        other_share: share(other),
    };

    Summary {
        episodes: records.len(),
        tasks: tasks
            .into_iter()
            .map(|(((_, suite), task_id), (task_name, acc))| TaskSummary {
                suite,
                task_id,
                task_name,
                stats: acc.stats(),
            })
            .collect(),
        suites: suite_rows,
        average,
        categories,
        time,
    }
}

// ---------------------------------------------------------------------------
// Reports
// ---------------------------------------------------------------------------

fn pct(rate: Option<f64>) -> String {
    rate.map_or_else(|| "-".to_string(), |r| format!("{:.1}%", 100.0 * r))
}

fn ci(s: &Stats) -> String {
    if s.n == 0 {
        "-".to_string()
    } else {
        format!("[{:.1}, {:.1}]", 100.0 * s.ci_low, 100.0 * s.ci_high)
    }
}

fn steps(s: &Stats) -> String {
    s.mean_steps
        .map_or_else(|| "-".to_string(), |m| format!("{m:.1}"))
}

fn notes(s: &Stats) -> String {
    let mut v = Vec::new();
    if s.errors > 0 {
        v.push(format!(
            "{} ERROR{}",
            s.errors,
            if s.errors == 1 { "" } else { "S" }
        ));
    }
    if s.unavailable > 0 {
        v.push(format!("{} unavailable", s.unavailable));
    }
    if s.retried > 0 {
        v.push(format!("{} retried", s.retried));
    }
    v.join(", ")
}

fn cell(s: &Stats) -> String {
    if s.n == 0 {
        if s.unavailable > 0 {
            format!("- ({} unavail.)", s.unavailable)
        } else {
            "-".to_string()
        }
    } else {
        format!("{} n={}", pct(s.rate), s.n)
    }
}

/// Task names longer than this are shortened in the plain-text table.
const TASK_NAME_CHARS: usize = 44;

fn short(name: &str, max: usize) -> String {
    if name.chars().count() <= max {
        name.to_string()
    } else {
        let mut s: String = name.chars().take(max.saturating_sub(3)).collect();
        s.push_str("...");
        s
    }
}

/// Aligned plain-text columns; `right[i]` right-aligns column i. Lines are trimmed at the end.
fn aligned(rows: &[Vec<String>], right: &[bool]) -> String {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let width: Vec<usize> = (0..cols)
        .map(|c| {
            rows.iter()
                .filter_map(|r| r.get(c))
                .map(|s| s.chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    let mut out = String::new();
    for r in rows {
        let mut line = String::new();
        for (c, s) in r.iter().enumerate() {
            if c > 0 {
                line.push_str("  ");
            }
            let pad = width[c] - s.chars().count();
            if right.get(c).copied().unwrap_or(false) {
                line.extend(std::iter::repeat_n(' ', pad));
                line.push_str(s);
            } else {
                line.push_str(s);
                line.extend(std::iter::repeat_n(' ', pad));
            }
        }
        out.push_str(line.trim_end());
        out.push('\n');
    }
    out
}

fn time_line(t: &TimeBreakdown) -> String {
    format!(
        "time: {:.1} s of episode wall time: simulation {:.1} s ({:.1}%), rendering {:.1} s ({:.1}%), \
         policy {:.1} s ({:.1}%), other {:.1} s ({:.1}%)",
        t.wall_s,
        t.sim_s,
        100.0 * t.sim_share,
        t.render_s,
        100.0 * t.render_share,
        t.policy_s,
        100.0 * t.policy_share,
        t.other_s,
        100.0 * t.other_share
    )
}

fn warning_lines(s: &Summary) -> Vec<String> {
    let p = &s.average.pooled;
    let mut v = Vec::new();
    if p.errors > 0 {
        v.push(format!(
            "WARNING: {} episode{} ended in an error (failed twice) and {} not counted: the \
             evaluation is incomplete; run the same command again to retry {}.",
            p.errors,
            if p.errors == 1 { "" } else { "s" },
            if p.errors == 1 { "is" } else { "are" },
            if p.errors == 1 { "it" } else { "them" },
        ));
    }
    if p.unavailable > 0 {
        v.push(format!(
            "{} episode{} unavailable (task assets missing), not counted.",
            p.unavailable,
            if p.unavailable == 1 { "" } else { "s" }
        ));
    }
    if p.retried > 0 {
        v.push(format!(
            "{} episode{} retried after a worker failure.",
            p.retried,
            if p.retried == 1 { "" } else { "s" }
        ));
    }
    v
}

/// The plain-text report printed at the end of a run: per task and per suite (n, success rate,
/// 95% Wilson interval, mean steps, notes), the average over suites and the pooled rate, the
/// category table when there is one, warnings, and where the time went.
pub fn table(s: &Summary) -> String {
    let header = |first: &str, second: &str| {
        [first, second, "n", "success", "95% CI", "steps", "notes"]
            .map(String::from)
            .to_vec()
    };
    let right = [false, false, true, true, true, true, false];
    let mut rows = vec![header("suite", "task")];
    for t in &s.tasks {
        rows.push(vec![
            t.suite.clone(),
            format!("{:>2} {}", t.task_id, short(&t.task_name, TASK_NAME_CHARS)),
            t.stats.n.to_string(),
            pct(t.stats.rate),
            ci(&t.stats),
            steps(&t.stats),
            notes(&t.stats),
        ]);
    }
    let mut out = aligned(&rows, &right);
    out.push('\n');

    let mut rows = vec![header("suite", "")];
    for su in &s.suites {
        rows.push(vec![
            su.suite.clone(),
            format!("{} task{}", su.tasks, if su.tasks == 1 { "" } else { "s" }),
            su.stats.n.to_string(),
            pct(su.stats.rate),
            ci(&su.stats),
            steps(&su.stats),
            notes(&su.stats),
        ]);
    }
    if s.suites.len() > 1 {
        let p = &s.average.pooled;
        rows.push(vec![
            "average".into(),
            format!("mean of {} suites", s.average.suites),
            String::new(),
            pct(s.average.mean_of_suites),
            String::new(),
            String::new(),
            String::new(),
        ]);
        rows.push(vec![
            "pooled".into(),
            "all episodes".into(),
            p.n.to_string(),
            pct(p.rate),
            ci(p),
            steps(p),
            notes(p),
        ]);
    }
    out.push_str(&aligned(&rows, &right));

    if let Some(c) = &s.categories {
        out.push('\n');
        let mut head = vec!["category".to_string()];
        head.extend(c.suites.iter().cloned());
        head.push("all".into());
        let mut rows = vec![head];
        for r in &c.rows {
            let mut row = vec![r.category.clone()];
            row.extend(r.by_suite.iter().map(cell));
            row.push(cell(&r.all));
            rows.push(row);
        }
        let right: Vec<bool> = (0..rows[0].len()).map(|i| i > 0).collect();
        out.push_str(&aligned(&rows, &right));
    }

    out.push('\n');
    for w in warning_lines(s) {
        out.push_str(&w);
        out.push('\n');
    }
    out.push_str(&time_line(&s.time));
    out.push('\n');
    out
}

fn md_escape(s: &str) -> String {
    s.replace('|', "\\|")
}

/// The Markdown report (`summary.md`): the same content as [`table`], as Markdown tables with
/// full task names.
pub fn markdown(s: &Summary) -> String {
    let mut out = String::from("# fram-eval summary\n\n");
    for w in warning_lines(s) {
        if w.starts_with("WARNING") {
            out.push_str(&format!("**{w}**\n\n"));
        } else {
            out.push_str(&format!("{w}\n\n"));
        }
    }
    out.push_str("## Suites\n\n| suite | tasks | n | success | 95% CI | mean steps | notes |\n");
    out.push_str("|---|---:|---:|---:|---:|---:|---|\n");
    for su in &s.suites {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            md_escape(&su.suite),
            su.tasks,
            su.stats.n,
            pct(su.stats.rate),
            ci(&su.stats),
            steps(&su.stats),
            notes(&su.stats)
        ));
    }
    let p = &s.average.pooled;
    out.push_str(&format!(
        "| **average** (mean of {} suites) | | | **{}** | | | |\n",
        s.average.suites,
        pct(s.average.mean_of_suites)
    ));
    out.push_str(&format!(
        "| pooled | | {} | {} | {} | {} | {} |\n\n",
        p.n,
        pct(p.rate),
        ci(p),
        steps(p),
        notes(p)
    ));

    out.push_str(
        "## Tasks\n\n| suite | task | name | n | success | 95% CI | mean steps | notes |\n",
    );
    out.push_str("|---|---:|---|---:|---:|---:|---:|---|\n");
    for t in &s.tasks {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            md_escape(&t.suite),
            t.task_id,
            md_escape(&t.task_name),
            t.stats.n,
            pct(t.stats.rate),
            ci(&t.stats),
            steps(&t.stats),
            notes(&t.stats)
        ));
    }

    if let Some(c) = &s.categories {
        out.push_str("\n## Perturbation categories\n\n| category |");
        for su in &c.suites {
            out.push_str(&format!(" {} |", md_escape(su)));
        }
        out.push_str(" all |\n|---|");
        out.push_str(&"---:|".repeat(c.suites.len() + 1));
        out.push('\n');
        for r in &c.rows {
            out.push_str(&format!("| {} |", md_escape(&r.category)));
            for st in r.by_suite.iter().chain(std::iter::once(&r.all)) {
                out.push_str(&format!(" {} |", cell(st)));
            }
            out.push('\n');
        }
    }
    out.push_str(&format!("\n{}\n", time_line(&s.time)));
    out
}

/// Writes `bytes` to `path` atomically ([`crate::util::fs::write_bytes`]): on failure `path` is
/// untouched and no temporary is left.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    crate::util::fs::write_bytes(path, bytes).map_err(io_err(path, "write"))
}

/// Writes `dir/summary.json` and `dir/summary.md`, each atomically (creating `dir` if needed).
pub fn write_summary(dir: &Path, summary: &Summary) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_err(dir, "create the output directory"))?;
    let json_path = dir.join(SUMMARY_JSON);
    let mut json = serde_json::to_string_pretty(summary).map_err(|e| ResultsError::Io {
        path: json_path.clone(),
        what: "serialise the summary",
        source: std::io::Error::other(e),
    })?;
    json.push('\n');
    write_atomic(&json_path, json.as_bytes())?;
    write_atomic(&dir.join(SUMMARY_MD), markdown(summary).as_bytes())
}

// ---------------------------------------------------------------------------
// Merge
// ---------------------------------------------------------------------------

/// Combines the episode logs of `dirs` (e.g. the shards of a cluster array job) into
/// `out/episodes.jsonl`, written atomically, records sorted by key. A key in several inputs
/// keeps the first done record (input order, then line order) with a warning when another
/// input disagrees or repeats it; an `error` record is superseded by a later done one. Inputs are
/// not modified (a torn last line is skipped with a warning). `out` must not hold an episode log
/// yet. The caller then summarises the returned records.
pub fn merge(dirs: &[PathBuf], out: &Path) -> Result<(Vec<EpisodeRecord>, Vec<String>)> {
    if dirs.is_empty() {
        return Err(ResultsError::NoInputs);
    }
    let out_log = out.join(LOG_FILE);
    if out_log.exists() {
        return Err(ResultsError::OutputExists { path: out_log });
    }
    let mut d = Dedup::default();
    for dir in dirs {
        let path = dir.join(LOG_FILE);
        let bytes = read_bytes(&path)?;
        let parsed = parse_log(&path, &bytes)?;
        if let Some((_, line, len)) = parsed.torn {
            d.warnings.push(torn_warning(&path, line, len, false));
        }
        for (line, rec) in parsed.records {
            d.add(rec, format!("{}:{line}", path.display()));
        }
    }
    let (mut records, warnings) = d.finish();
    records.sort_by_key(EpisodeRecord::key);

    std::fs::create_dir_all(out).map_err(io_err(out, "create the output directory"))?;
    let mut text = String::new();
    for r in &records {
        // Records were checked when read, so they serialise.
        let line = serde_json::to_string(r).map_err(|e| ResultsError::BadRecord {
            path: out_log.clone(),
            key: r.key(),
            reason: e.to_string(),
        })?;
        text.push_str(&line);
        text.push('\n');
    }
    write_atomic(&out_log, text.as_bytes())?;
    Ok((records, warnings))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(suite: &str, task: usize, init: usize, outcome: Outcome) -> EpisodeRecord {
        EpisodeRecord {
            suite: suite.to_string(),
            task_id: task,
            task_name: format!("task {task} of {suite}"),
            init_state: init,
            outcome,
            success: outcome == Outcome::Success,
            steps: 100,
            seconds: 10.0,
            retries: 0,
            worker_restarts: 0,
            sim_s: 4.0,
            render_s: 3.0,
            policy_s: 1.0,
            category: None,
            error: (outcome == Outcome::Error).then(|| "worker died twice".to_string()),
        }
    }

    fn key(suite: &str, task: usize, init: usize) -> EpisodeKey {
        EpisodeKey {
            suite: suite.to_string(),
            task_id: task,
            init_state: init,
        }
    }

    fn line(r: &EpisodeRecord) -> String {
        serde_json::to_string(r).unwrap() + "\n"
    }

    fn assert_close(a: f64, b: f64, what: &str) {
        assert!((a - b).abs() < 1e-9, "{what}: {a} != {b}");
    }

    #[test]
    fn append_then_reopen_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("a").join("b");
        let (mut log, done) = EpisodeLog::open(&out).unwrap();
        assert!(done.is_empty());
        let mut r = rec("libero_goal", 2, 7, Outcome::Unavailable);
        r.category = Some("Light Conditions".into());
        r.error = Some("missing texture".into());
        log.append(&r).unwrap();
        log.append(&rec("libero_goal", 2, 8, Outcome::Success))
            .unwrap();
        drop(log);
        let (log, done) = EpisodeLog::open(&out).unwrap();
        assert!(log.warnings().is_empty(), "{:?}", log.warnings());
        assert_eq!(done, vec![r, rec("libero_goal", 2, 8, Outcome::Success)]);
        // Optional fields absent when unset; outcome spelled in lower case.
        let text = std::fs::read_to_string(log.path()).unwrap();
        let second = text.lines().nth(1).unwrap();
        assert!(second.contains("\"outcome\":\"success\""), "{second}");
        assert!(!second.contains("category") && !second.contains("error"));
    }

    #[test]
    fn torn_last_line_is_dropped_and_appends_stay_valid() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(LOG_FILE);
        let a = rec("libero_10", 0, 0, Outcome::Success);
        let b = rec("libero_10", 0, 1, Outcome::Failure);
        let good = line(&a) + &line(&b);
        let torn = &line(&rec("libero_10", 0, 2, Outcome::Success))[..40];
        std::fs::write(&path, format!("{good}{torn}")).unwrap();

        let (mut log, done) = EpisodeLog::open(dir.path()).unwrap();
        assert_eq!(done, vec![a.clone(), b.clone()]);
        assert_eq!(log.warnings().len(), 1);
        assert!(
            log.warnings()[0].contains(&format!("{}:3:", path.display())),
            "{:?}",
            log.warnings()
        );
        assert_eq!(std::fs::read_to_string(&path).unwrap(), good);

        let c = rec("libero_10", 0, 2, Outcome::Success);
        log.append(&c).unwrap();
        drop(log);
        let (log, done) = EpisodeLog::open(dir.path()).unwrap();
        assert!(log.warnings().is_empty());
        assert_eq!(done, vec![a, b, c]);
        for l in std::fs::read_to_string(&path).unwrap().lines() {
            serde_json::from_str::<EpisodeRecord>(l).unwrap();
        }
    }

    #[test]
    fn complete_last_line_without_newline_is_kept() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(LOG_FILE);
        let a = rec("libero_10", 1, 0, Outcome::Success);
        std::fs::write(&path, line(&a).trim_end()).unwrap();
        let (mut log, done) = EpisodeLog::open(dir.path()).unwrap();
        assert_eq!(done, vec![a.clone()]);
        assert!(log.warnings().is_empty());
        let b = rec("libero_10", 1, 1, Outcome::Failure);
        log.append(&b).unwrap();
        drop(log);
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            line(&a) + &line(&b)
        );
    }

    #[test]
    fn corrupt_lines_are_errors_naming_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(LOG_FILE);
        let a = line(&rec("libero_10", 0, 0, Outcome::Success));
        let b = line(&rec("libero_10", 0, 1, Outcome::Success));
        let cases = [
            // garbage in the middle
            format!("{a}{{\"suite\": tru\n{b}"),
            // an invalid last line that does end in a newline is not torn
            format!("{a}{b}not json\n"),
            // a record whose success contradicts its outcome
            format!("{a}{}", a.replace("\"success\":true", "\"success\":false")),
        ];
        let lines = [2, 3, 2];
        for (text, want) in cases.iter().zip(lines) {
            std::fs::write(&path, text).unwrap();
            let err = EpisodeLog::open(dir.path()).unwrap_err();
            match &err {
                ResultsError::Corrupt { line, .. } => assert_eq!(*line, want, "{err}"),
                other => panic!("unexpected error {other:?}"),
            }
            let msg = err.to_string();
            assert!(
                msg.starts_with(&format!("{}:{want}:", path.display())),
                "{msg}"
            );
            // The file is left as it was.
            assert_eq!(&std::fs::read_to_string(&path).unwrap(), text);
        }
    }

    #[test]
    fn append_refuses_records_that_would_not_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let (mut log, _) = EpisodeLog::open(dir.path()).unwrap();
        let mut r = rec("libero_10", 0, 0, Outcome::Success);
        r.policy_s = f64::NAN;
        let err = log.append(&r).unwrap_err();
        assert!(matches!(err, ResultsError::BadRecord { .. }), "{err:?}");
        assert!(err.to_string().contains("policy_s"), "{err}");
        assert_eq!(std::fs::read(log.path()).unwrap().len(), 0);
    }

    #[test]
    fn duplicates_keep_the_first_done_record_and_errors_are_superseded() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(LOG_FILE);
        let first = rec("libero_object", 3, 0, Outcome::Failure);
        let again = rec("libero_object", 3, 0, Outcome::Success);
        let err = rec("libero_object", 3, 1, Outcome::Error);
        let retry = rec("libero_object", 3, 1, Outcome::Success);
        std::fs::write(
            &path,
            line(&first) + &line(&err) + &line(&again) + &line(&retry),
        )
        .unwrap();
        let (log, done) = EpisodeLog::open(dir.path()).unwrap();
        assert_eq!(done, vec![first, retry]);
        assert_eq!(log.warnings().len(), 1, "{:?}", log.warnings());
        let w = &log.warnings()[0];
        assert!(
            w.contains(":3:") && w.contains(":1") && w.contains("kept"),
            "{w}"
        );
    }

    #[test]
    fn pending_skips_done_and_retries_errors() {
        let all: Vec<EpisodeKey> = (0..5).map(|i| key("libero_spatial", 0, i)).collect();
        let done = vec![
            rec("libero_spatial", 0, 0, Outcome::Success),
            rec("libero_spatial", 0, 1, Outcome::Failure),
            rec("libero_spatial", 0, 2, Outcome::Error),
            rec("libero_spatial", 0, 3, Outcome::Unavailable),
            rec("libero_goal", 0, 4, Outcome::Success), // another suite: not this key
        ];
        assert_eq!(pending(&all, &done), vec![all[2].clone(), all[4].clone()]);
        let mut reversed = all.clone();
        reversed.reverse();
        reversed.push(all[4].clone());
        assert_eq!(
            pending(&reversed, &done),
            vec![all[4].clone(), all[2].clone()]
        );
        assert_eq!(pending(&all, &[]), all);
    }

    #[test]
    fn shards_partition_the_episodes_deterministically() {
        let mut all = Vec::new();
        for suite in ["libero_goal", "libero_10"] {
            for task in 0..3 {
                for init in 0..7 {
                    all.push(key(suite, task, init));
                }
            }
        }
        let mut shuffled = all.clone();
        shuffled.reverse();
        shuffled.swap(3, 20);
        for count in 1..=5 {
            let shards: Vec<Vec<EpisodeKey>> = (0..count).map(|i| shard(&all, i, count)).collect();
            let mut union: Vec<EpisodeKey> = shards.iter().flatten().cloned().collect();
            let total = union.len();
            union.sort();
            union.dedup();
            assert_eq!(total, union.len(), "shards of {count} overlap");
            let mut want = all.clone();
            want.sort();
            assert_eq!(union, want, "shards of {count} miss episodes");
            let sizes: Vec<usize> = shards.iter().map(Vec::len).collect();
            let (lo, hi) = (sizes.iter().min().unwrap(), sizes.iter().max().unwrap());
            assert!(hi - lo <= 1, "unbalanced {sizes:?}");
            for (i, s) in shards.iter().enumerate() {
                assert_eq!(&shard(&shuffled, i, count), s, "order-dependent shard");
            }
        }
        assert!(shard(&all, 2, 2).is_empty());
        assert!(shard(&all, 0, 0).is_empty());
    }

    #[test]
    fn parse_shard_accepts_i_of_n_only() {
        assert_eq!(parse_shard("0/4").unwrap(), (0, 4));
        assert_eq!(parse_shard(" 3 / 4 ").unwrap(), (3, 4));
        assert_eq!(parse_shard("0/1").unwrap(), (0, 1));
        for (bad, why) in [
            ("4/4", "smaller"),
            ("1/0", "at least 1"),
            ("a/2", "index"),
            ("-1/2", "index"),
            ("1/2/3", "count"),
            ("1", "no '/'"),
            ("", "no '/'"),
        ] {
            let msg = parse_shard(bad).unwrap_err().to_string();
            assert!(
                msg.contains(&format!("{bad:?}")) && msg.contains(why),
                "{bad}: {msg}"
            );
        }
    }

    #[test]
    fn wilson_matches_known_values() {
        // Expected values from the closed form
        //   c = (p + z²/2n) / (1 + z²/n),  h = z/(1 + z²/n)·sqrt(p(1−p)/n + z²/4n²),
        // evaluated in double precision with z = 1.959964.
        let cases = [
            (45, 50, 0.786_397_684_5, 0.956_524_235_3),
            (0, 10, 0.0, 0.277_532_803_0),
            (10, 10, 0.722_467_197_0, 1.0),
            (1, 2, 0.094_531_204_6, 0.905_468_795_4),
            (7, 9, 0.452_588_966_7, 0.936_774_893_5),
            (0, 1, 0.0, 0.793_450_688_2),
        ];
        for (s, n, lo, hi) in cases {
            let (a, b) = wilson(s, n, Z95);
            assert!((a - lo).abs() < 1e-9, "{s}/{n}: lo {a} != {lo}");
            assert!((b - hi).abs() < 1e-9, "{s}/{n}: hi {b} != {hi}");
        }
        assert_eq!(wilson(0, 0, Z95), (0.0, 1.0));
        assert_eq!(wilson(12, 10, Z95), wilson(10, 10, Z95));
    }

    /// Suite libero_spatial: task 0 = 3 successes, 1 failure, 1 unavailable; task 1 = 1 success,
    /// 1 failure, 1 error. Suite libero_goal: task 5 = 1 success, 1 failure (both with a
    /// category). Spatial 4/6, goal 1/2 → average (2/3 + 1/2)/2 = 7/12, pooled 5/8.
    fn hand_made() -> Vec<EpisodeRecord> {
        let mut v = Vec::new();
        let sp = "libero_spatial";
        for (i, o) in [
            Outcome::Success,
            Outcome::Success,
            Outcome::Failure,
            Outcome::Success,
            Outcome::Unavailable,
        ]
        .into_iter()
        .enumerate()
        {
            let mut r = rec(sp, 0, i, o);
            r.steps = 10 * (i + 1); // counted: 10, 20, 30, 40
            v.push(r);
        }
        let mut r = rec(sp, 1, 0, Outcome::Success);
        r.retries = 1;
        r.steps = 50;
        v.push(r);
        v.push(rec(sp, 1, 1, Outcome::Failure)); // 100 steps
        v.push(rec(sp, 1, 2, Outcome::Error));
        let goal = "libero_goal";
        let mut a = rec(goal, 5, 0, Outcome::Success);
        a.category = Some("camera".into());
        let mut b = rec(goal, 5, 1, Outcome::Failure);
        b.category = Some("light".into());
        // goal comes first in the input; the report still lists spatial first.
        let mut all = vec![a, b];
        all.extend(v);
        all
    }

    #[test]
    fn summarize_counts_rates_averages_and_time() {
        let s = summarize(&hand_made());
        assert_eq!(s.episodes, 10);
        let names: Vec<(&str, usize)> = s
            .tasks
            .iter()
            .map(|t| (t.suite.as_str(), t.task_id))
            .collect();
        assert_eq!(
            names,
            [
                ("libero_spatial", 0),
                ("libero_spatial", 1),
                ("libero_goal", 5)
            ]
        );
        let t0 = &s.tasks[0].stats;
        assert_eq!(
            (t0.n, t0.successes, t0.unavailable, t0.errors),
            (4, 3, 1, 0)
        );
        assert_close(t0.rate.unwrap(), 0.75, "task 0 rate");
        assert_close(t0.mean_steps.unwrap(), 25.0, "task 0 steps");
        let (lo, hi) = wilson(3, 4, Z95);
        assert_close(t0.ci_low, lo, "task 0 lo");
        assert_close(t0.ci_high, hi, "task 0 hi");
        let t1 = &s.tasks[1].stats;
        assert_eq!((t1.n, t1.successes, t1.errors, t1.retried), (2, 1, 1, 1));
        assert_close(t1.mean_steps.unwrap(), 75.0, "task 1 steps");

        assert_eq!(s.suites[0].suite, "libero_spatial");
        assert_eq!(s.suites[0].tasks, 2);
        let sp = &s.suites[0].stats;
        assert_eq!(
            (sp.n, sp.successes, sp.unavailable, sp.errors),
            (6, 4, 1, 1)
        );
        assert_close(sp.rate.unwrap(), 4.0 / 6.0, "spatial rate");
        assert_close(s.suites[1].stats.rate.unwrap(), 0.5, "goal rate");

        assert_eq!(s.average.suites, 2);
        assert_close(s.average.mean_of_suites.unwrap(), 7.0 / 12.0, "average");
        let p = &s.average.pooled;
        assert_eq!((p.n, p.successes, p.errors, p.unavailable), (8, 5, 1, 1));
        assert_close(p.rate.unwrap(), 5.0 / 8.0, "pooled");

        let c = s.categories.as_ref().expect("categories present");
        assert_eq!(c.suites, ["libero_spatial", "libero_goal"]);
        let cats: Vec<&str> = c.rows.iter().map(|r| r.category.as_str()).collect();
        assert_eq!(cats, ["camera", "light", "uncategorised"]);
        assert_eq!(c.rows[0].by_suite[0].n, 0);
        assert_eq!(c.rows[0].by_suite[1].n, 1);
        assert_close(c.rows[0].all.rate.unwrap(), 1.0, "camera");
        assert_close(c.rows[1].all.rate.unwrap(), 0.0, "light");
        assert_eq!(c.rows[2].all.n, 6);

        // 10 episodes × (10 s wall, 4 sim, 3 render, 1 policy).
        assert_close(s.time.wall_s, 100.0, "wall");
        assert_close(s.time.other_s, 20.0, "other");
        assert_close(s.time.sim_share, 0.4, "sim share");
        assert_close(s.time.policy_share, 0.1, "policy share");

        // No categories, no counted episodes.
        let empty = summarize(&[rec("libero_10", 0, 0, Outcome::Unavailable)]);
        assert!(empty.categories.is_none());
        assert_eq!(empty.average.mean_of_suites, None);
        assert_eq!(empty.suites[0].stats.rate, None);
        assert_eq!(empty.suites[0].stats.unavailable, 1);
    }

    #[test]
    fn summarize_ignores_duplicates_and_superseded_errors() {
        let mut v = vec![
            rec("libero_10", 0, 0, Outcome::Error),
            rec("libero_10", 0, 1, Outcome::Failure),
        ];
        v.push(rec("libero_10", 0, 0, Outcome::Success));
        v.push(rec("libero_10", 0, 1, Outcome::Success));
        let s = summarize(&v);
        let st = &s.suites[0].stats;
        assert_eq!((st.n, st.successes, st.errors), (2, 1, 0));
    }

    #[test]
    fn table_shows_rows_aligned_with_warnings() {
        let s = summarize(&hand_made());
        let t = table(&s);
        for want in [
            "75.0%",
            "66.7%",
            "58.3%",
            "62.5%",
            "mean of 2 suites",
            "1 ERROR",
            "1 unavailable",
            "1 retried",
            "WARNING: 1 episode ended in an error",
            "camera",
            "100.0% n=1",
            "simulation 40.0 s (40.0%)",
        ] {
            assert!(t.contains(want), "missing {want:?} in\n{t}");
        }
        // The task block: the success column ends at the same character in every row.
        let block: Vec<&str> = t.lines().take_while(|l| !l.is_empty()).collect();
        assert_eq!(block.len(), 4, "{t}");
        let end_of = |l: &str| {
            let c: Vec<char> = l.chars().collect();
            c.iter().position(|&ch| ch == '%').map(|p| p + 1)
        };
        let header_end = block[0].find("success").unwrap() + "success".len();
        for l in &block[1..] {
            assert_eq!(end_of(l), Some(header_end), "misaligned {l:?}\n{t}");
        }
        let md = markdown(&s);
        assert!(md.contains("**WARNING: 1 episode"), "{md}");
        assert!(
            md.contains("| **average** (mean of 2 suites) | | | **58.3%**"),
            "{md}"
        );
        assert!(md.contains("task 0 of libero_spatial"));
    }

    #[test]
    fn write_summary_writes_both_files_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let s = summarize(&hand_made());
        write_summary(&out, &s).unwrap();
        write_summary(&out, &s).unwrap(); // overwriting works
        let back: Summary =
            serde_json::from_str(&std::fs::read_to_string(out.join(SUMMARY_JSON)).unwrap())
                .unwrap();
        assert_eq!(back, s);
        let md = std::fs::read_to_string(out.join(SUMMARY_MD)).unwrap();
        assert_eq!(md, markdown(&s));
        let mut names: Vec<String> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        assert_eq!(names, [SUMMARY_JSON, SUMMARY_MD]);
    }

    #[test]
    fn merge_combines_shards_and_reports_conflicts() {
        let dir = tempfile::tempdir().unwrap();
        let (d1, d2, out) = (
            dir.path().join("s0"),
            dir.path().join("s1"),
            dir.path().join("all"),
        );
        let a = rec("libero_10", 0, 0, Outcome::Success);
        let b1 = rec("libero_10", 0, 1, Outcome::Failure);
        let b2 = rec("libero_10", 0, 1, Outcome::Success);
        let c = rec("libero_10", 0, 2, Outcome::Failure);
        let e = rec("libero_10", 1, 0, Outcome::Error);
        let e2 = rec("libero_10", 1, 0, Outcome::Success);
        for (d, rs) in [(&d1, vec![&c, &b1, &e]), (&d2, vec![&b2, &a, &e2])] {
            let (mut log, _) = EpisodeLog::open(d).unwrap();
            for r in rs {
                log.append(r).unwrap();
            }
        }
        // A torn tail in an input is skipped, and the input is left as it was.
        let mut f = OpenOptions::new()
            .append(true)
            .open(d2.join(LOG_FILE))
            .unwrap();
        f.write_all(b"{\"suite\":").unwrap();
        drop(f);
        let before = std::fs::read(d2.join(LOG_FILE)).unwrap();

        let (records, warnings) = merge(&[d1.clone(), d2.clone()], &out).unwrap();
        assert_eq!(records, vec![a, b1.clone(), c, e2]);
        assert_eq!(warnings.len(), 2, "{warnings:?}");
        assert!(warnings.iter().any(|w| w.contains("torn")), "{warnings:?}");
        let conflict = warnings.iter().find(|w| !w.contains("torn")).unwrap();
        assert!(
            conflict.contains("libero_10 task 0 init 1")
                && conflict.contains("success here but failure")
                && conflict.contains(&d1.join(LOG_FILE).display().to_string()),
            "{conflict}"
        );
        assert_eq!(std::fs::read(d2.join(LOG_FILE)).unwrap(), before);
        let (back, w) = read_log(&out.join(LOG_FILE)).unwrap();
        assert!(w.is_empty());
        assert_eq!(back, records);

        // The output exists now: a second merge into it is refused, as is merging into an input.
        for target in [&out, &d1] {
            let err = merge(&[d1.clone(), d2.clone()], target).unwrap_err();
            assert!(matches!(err, ResultsError::OutputExists { .. }), "{err:?}");
        }
        // A missing input names its log.
        let missing = dir.path().join("nope");
        let err = merge(std::slice::from_ref(&missing), &dir.path().join("x")).unwrap_err();
        assert!(
            err.to_string()
                .contains(&missing.join(LOG_FILE).display().to_string()),
            "{err}"
        );
        assert!(matches!(
            merge(&[], &dir.path().join("y")),
            Err(ResultsError::NoInputs)
        ));
    }

    #[test]
    fn a_second_run_with_other_settings_is_refused() {
        let dir = tempfile::tempdir().expect("tmp");
        let run = serde_json::json!({"checkpoint": "a", "max_steps": 330});
        ensure_same_run(dir.path(), &run).expect("first");
        ensure_same_run(dir.path(), &run).expect("same again");
        let other = serde_json::json!({"checkpoint": "b", "max_steps": 330});
        let err = ensure_same_run(dir.path(), &other).expect_err("other checkpoint");
        let msg = err.to_string();
        assert!(
            msg.contains("checkpoint") && msg.contains("\"a\"") && msg.contains("another --out"),
            "{msg}"
        );
    }
}
