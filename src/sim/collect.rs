//! `fram-eval collect`: demonstrations from the scripted pick-and-place expert
//! (`scripts/sim/expert.py`) in the real LIBERO simulator, written in the LIBERO HDF5 schema.
//!
//! Owns the EXPERT request, the attempt scheduler over simulator workers, the per-task output
//! files and resume. An attempt `a` of a task starts from a seeded random reset (seed
//! `--seed + a`: LIBERO samples fixture and object placements), never from the benchmark's init
//! states. The worker runs the expert without rendering and returns its actions and the settled
//! first state; a successful attempt is then replayed here like `fram-eval replay` (seeded reset to
//! `states[0]`, the actions open loop, every frame rendered at `--render` px) and kept only when
//! the replay reaches LIBERO's success check too, so the stored actions reproduce success from
//! `states[0]`. Frame t is the observation before `actions[t]` (`data@obs_alignment =
//! "before_action"`). Demos are kept in attempt order (the same file for any `--workers`).
//!
//! Files: `OUT/<task_name>_demo.hdf5`, built under a hidden staging name and renamed when the task
//! is complete; a task whose file exists with at least `--episodes` demos is skipped. Resume: an
//! interrupted or failed task keeps its demos in `OUT/<task_name>_demo.hdf5.partial`; the next
//! run (same `--seed` and `--render`) copies them and goes on at the next attempt, and a finished
//! file with fewer than `--episodes` demos is extended the same way. A task whose first
//! [`GIVE_UP_AFTER`] attempts all fail is given up (no file).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use super::protocol::{ElemType, Kind, Message};
use super::replay::{replayed_record, ReplayError};
use super::worker::{Render, SimWorkerError, Worker, WorkerSetup};
use crate::data::labels_file::{put_attr, put_str};
use crate::data::libero::{Ctx, DataError, LiberoFile, ObsAlignment, OBS_ALIGNMENT_ATTR};
use crate::data::libero_writer::{DemoRecord, LiberoWriter, DATA_STR_ATTRS};

#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error(transparent)]
    Sim(#[from] SimWorkerError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// The task's goal is not one the expert can do (e.g. opening a drawer).
    #[error("the scripted expert cannot do {0}")]
    Unsupported(String),
    #[error("{0}")]
    Invalid(String),
    #[error("{path}: {action}: {source}")]
    Io {
        path: String,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
}

/// What to collect.
#[derive(Debug, Clone)]
pub struct CollectOptions {
    pub suite: String,
    /// Task ids (default: all of the suite).
    pub tasks: Option<Vec<usize>>,
    /// Successful demos per task.
    pub episodes: usize,
    /// Camera size of both views.
    pub render: usize,
    pub out: PathBuf,
    /// Seed of attempt 0 (attempt a uses `seed + a`).
    pub seed: u64,
    /// Attempts per task (default 3 × episodes).
    pub max_attempts: Option<usize>,
    /// Step limit of one expert episode.
    pub max_steps: usize,
    pub workers: usize,
}

/// One EXPERT reply.
#[derive(Debug, Clone)]
pub struct ExpertEpisode {
    pub success: bool,
    pub steps: usize,
    /// The expert's last phase (e.g. `retreat`, or where it gave up).
    pub phase: String,
    pub actions: Vec<[f64; 7]>,
    /// `states[0]`: the settled scene after the seeded reset.
    pub init_state: Vec<f64>,
    pub model_xml: String,
    pub expert_s: f64,
    /// The `data` string attributes of a demo file of this env.
    pub dataset_attrs: Vec<(String, String)>,
}

/// Sends EXPERT `{seed, max_steps}` to a worker whose env was opened for a benchmark task.
/// An unsupported goal is [`CollectError::Unsupported`].
pub fn expert_episode(
    w: &mut Worker,
    seed: u64,
    max_steps: usize,
    timeout: Duration,
) -> Result<ExpertEpisode, CollectError> {
    let seed = seed & 0xffff_ffff;
    let m = Message::new(
        Kind::Expert,
        json!({"seed": seed, "max_steps": max_steps, "with_attrs": true}),
    );
    let what = format!("EXPERT seed {seed}");
    let r = match w.request(m, Kind::ExpertDone, &what, timeout) {
        Ok(r) => r,
        Err(SimWorkerError::Remote {
            code: Some(c),
            message,
            ..
        }) if c == "unsupported" => return Err(CollectError::Unsupported(message)),
        Err(e) => return Err(e.into()),
    };
    let bad = |e: super::protocol::ProtocolError| {
        CollectError::Invalid(format!("worker {}: {what} reply: {e}", w.id()))
    };
    let steps = r.meta_u64("steps").map_err(bad)? as usize;
    let acts = r
        .require("actions", ElemType::F64, &[Some(steps), Some(7)])
        .and_then(|a| a.to_f64())
        .map_err(bad)?;
    let init_state = r
        .require("init_state", ElemType::F64, &[None])
        .and_then(|a| a.to_f64())
        .map_err(bad)?;
    let xml = r.require("model_xml", ElemType::U8, &[None]).map_err(bad)?;
    let model_xml = String::from_utf8(xml.data.clone())
        .map_err(|e| CollectError::Invalid(format!("{what}: model_xml is not UTF-8: {e}")))?;
    let mut dataset_attrs = Vec::new();
    if let Some(Value::Object(a)) = r.meta.get("dataset_attrs") {
        for k in DATA_STR_ATTRS {
            let v = a.get(k).and_then(Value::as_str).ok_or_else(|| {
                CollectError::Invalid(format!("{what}: dataset_attrs has no string {k}"))
            })?;
            dataset_attrs.push((k.to_string(), v.to_string()));
        }
    }
    Ok(ExpertEpisode {
        success: r.meta_bool("success").map_err(bad)?,
        steps,
        phase: r.meta_str("phase").unwrap_or("").to_owned(),
        actions: acts
            .chunks_exact(7)
            .map(|c| std::array::from_fn(|j| c[j]))
            .collect(),
        init_state,
        model_xml,
        expert_s: r.meta_f64("expert_s").unwrap_or(0.0),
        dataset_attrs,
    })
}

/// The outcome of one attempt.
#[derive(Debug, Clone)]
pub struct Attempt {
    pub task_id: usize,
    pub attempt: usize,
    pub seed: u64,
    pub expert_success: bool,
    /// `None` when the expert failed (nothing replayed).
    pub replay_success: Option<bool>,
    pub steps: usize,
    pub phase: String,
    pub expert_s: f64,
    pub replay_s: f64,
}

/// Per task.
#[derive(Debug, Clone)]
pub struct TaskReport {
    pub task_id: usize,
    pub task_name: String,
    pub file: PathBuf,
    /// Demos in the file.
    pub demos: usize,
    /// The file was there already with enough demos.
    pub skipped: bool,
    pub attempts: usize,
    pub expert_successes: usize,
    /// Expert successes whose replay did not succeed (left out).
    pub replay_failures: usize,
    pub expert_s: f64,
    pub replay_s: f64,
    pub seconds: f64,
}

impl TaskReport {
    /// A task with `demos` in its file and no attempt made yet.
    fn unattempted(task_id: usize, task_name: &str, file: &Path, demos: usize) -> Self {
        Self {
            task_id,
            task_name: task_name.to_owned(),
            file: file.to_path_buf(),
            demos,
            skipped: false,
            attempts: 0,
            expert_successes: 0,
            replay_failures: 0,
            expert_s: 0.0,
            replay_s: 0.0,
            seconds: 0.0,
        }
    }
}

/// Progress callbacks (called from the collecting thread).
pub trait CollectProgress: Sync {
    /// A task starts: `target` demos wanted, at most `max_attempts` attempts.
    fn task_started(&self, task_id: usize, name: &str, target: usize, max_attempts: usize);
    /// An attempt finished (in attempt order); `kept` demos so far.
    fn attempt(&self, a: &Attempt, kept: usize);
    fn task_done(&self, r: &TaskReport);
    fn warn(&self, message: &str);
}

/// The file a task's demos go to.
pub fn task_file(out: &Path, task_name: &str) -> PathBuf {
    out.join(format!("{task_name}_demo.hdf5"))
}

/// Number of demos of an existing complete task file (None if there is none).
fn existing_demos(path: &Path) -> Result<Option<usize>, CollectError> {
    if !path.exists() {
        return Ok(None);
    }
    let f = LiberoFile::open(path)?;
    Ok(Some(f.demo_names().len()))
}

/// Runs `collect` over the selected tasks.
pub fn collect(
    opts: &CollectOptions,
    setup: &WorkerSetup,
    progress: &dyn CollectProgress,
    stop: &AtomicBool,
) -> Result<Vec<TaskReport>, CollectError> {
    if opts.episodes == 0 {
        return Err(CollectError::Invalid(
            "--episodes must be at least 1".into(),
        ));
    }
    if !(16..=2048).contains(&opts.render) {
        return Err(CollectError::Invalid(format!(
            "--render {}: expected 16..2048",
            opts.render
        )));
    }
    if opts.max_steps == 0 || opts.max_steps > 5000 {
        return Err(CollectError::Invalid("--max-steps must be 1..5000".into()));
    }
    let max_attempts = opts.max_attempts.unwrap_or(3 * opts.episodes);
    if max_attempts < opts.episodes {
        return Err(CollectError::Invalid(format!(
            "--max-attempts {max_attempts} is below --episodes {}",
            opts.episodes
        )));
    }
    std::fs::create_dir_all(&opts.out).map_err(io(&opts.out, "creating the output directory"))?;
    // The worker that lists the tasks goes on to collect the first one (saves a start-up).
    let mut lister = Worker::spawn(setup, 0)?;
    let tasks = lister.list_tasks(&[opts.suite.as_str()])?;
    let spare = std::sync::Mutex::new(Some(lister));
    if tasks.is_empty() {
        return Err(CollectError::Invalid(format!(
            "suite {} has no tasks",
            opts.suite
        )));
    }
    let selected: Vec<_> = match &opts.tasks {
        Some(ids) => {
            if let Some(bad) = ids.iter().find(|i| **i >= tasks.len()) {
                return Err(CollectError::Invalid(format!(
                    "--tasks {bad}: {} has tasks 0..{}",
                    opts.suite,
                    tasks.len() - 1
                )));
            }
            ids.iter().map(|i| tasks[*i].clone()).collect()
        }
        None => tasks,
    };
    let mut reports = Vec::new();
    for task in &selected {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let file = task_file(&opts.out, &task.name);
        if let Some(n) = existing_demos(&file)? {
            if n >= opts.episodes {
                let r = TaskReport {
                    skipped: true,
                    ..TaskReport::unattempted(task.task_id, &task.name, &file, n)
                };
                progress.task_done(&r);
                reports.push(r);
                continue;
            }
            progress.warn(&format!(
                "{} has {n} demos, fewer than --episodes {}: collecting more (the file is replaced when done)",
                file.display(),
                opts.episodes
            ));
        }
        progress.task_started(task.task_id, &task.name, opts.episodes, max_attempts);
        let r = collect_task(
            opts,
            setup,
            task.task_id,
            &task.name,
            &file,
            max_attempts,
            &spare,
            progress,
            stop,
        )?;
        progress.task_done(&r);
        reports.push(r);
    }
    if let Some(w) = spare.into_inner().ok().flatten() {
        w.close();
    }
    Ok(reports)
}

/// What a worker thread sends back per attempt.
type AttemptResult = Result<(Attempt, Option<(DemoRecord, Vec<(String, String)>)>), CollectError>;

/// One attempt: the expert, then (on success) the rendered replay.
fn run_attempt(
    w: &mut Worker,
    setup: &WorkerSetup,
    opts: &CollectOptions,
    task_id: usize,
    attempt: usize,
) -> AttemptResult {
    let seed = opts.seed.wrapping_add(attempt as u64) & 0xffff_ffff;
    let ep = expert_episode(w, seed, opts.max_steps, setup.timeout)?;
    let mut a = Attempt {
        task_id,
        attempt,
        seed,
        expert_success: ep.success,
        replay_success: None,
        steps: ep.steps,
        phase: ep.phase.clone(),
        expert_s: ep.expert_s,
        replay_s: 0.0,
    };
    if !ep.success || ep.actions.is_empty() {
        return Ok((a, None));
    }
    let t0 = Instant::now();
    let reset = w.reset_state_seeded(&ep.init_state, Some(seed), true)?;
    let acts: Vec<[f32; 7]> = ep
        .actions
        .iter()
        .map(|r| std::array::from_fn(|j| r[j] as f32))
        .collect();
    let obs = w.step(&acts, Render::Every, true, true)?;
    a.replay_s = t0.elapsed().as_secs_f64();
    a.replay_success = Some(obs.success);
    if !obs.success {
        return Ok((a, None));
    }
    a.steps = obs.steps;
    let flip = ep
        .dataset_attrs
        .iter()
        .any(|(k, v)| k == "macros_image_convention" && v == "opengl");
    let record = replayed_record(
        String::new(),
        ep.model_xml,
        ep.init_state,
        &ep.actions,
        &reset,
        &obs,
        opts.render,
        flip,
    )?;
    Ok((a, Some((record, ep.dataset_attrs))))
}

/// A worker with the task's env open.
fn open_worker(
    setup: &WorkerSetup,
    id: usize,
    opts: &CollectOptions,
    task_id: usize,
) -> Result<Worker, CollectError> {
    let mut w = Worker::spawn(setup, id)?;
    w.open_task(&opts.suite, task_id, opts.render, opts.seed)?;
    Ok(w)
}

/// One task's collection as configured: what the attempt threads and the intake share.
struct TaskJob<'a> {
    opts: &'a CollectOptions,
    setup: &'a WorkerSetup,
    task_id: usize,
    name: &'a str,
    max_attempts: usize,
    /// A started worker without an env yet (the one that listed the tasks), if any.
    spare: &'a std::sync::Mutex<Option<Worker>>,
    stop: &'a AtomicBool,
}

/// What the intake has collected of a task so far.
struct Collected {
    report: TaskReport,
    writer: Option<LiberoWriter>,
    seeds: Vec<u64>,
}

/// Collects one task into `file` (staged, renamed when complete).
#[allow(clippy::too_many_arguments)]
fn collect_task(
    opts: &CollectOptions,
    setup: &WorkerSetup,
    task_id: usize,
    name: &str,
    file: &Path,
    max_attempts: usize,
    spare: &std::sync::Mutex<Option<Worker>>,
    progress: &dyn CollectProgress,
    stop: &AtomicBool,
) -> Result<TaskReport, CollectError> {
    let t0 = Instant::now();
    let job = TaskJob {
        opts,
        setup,
        task_id,
        name,
        max_attempts,
        spare,
        stop,
    };
    let staging = opts.out.join(format!(".{name}_demo.hdf5.collecting"));
    if staging.exists() {
        std::fs::remove_file(&staging).map_err(io(&staging, "removing a stale staging file"))?;
    }
    let mut c = start_task(&job, file, &staging, progress)?;
    let next = AtomicUsize::new(c.report.attempts);
    let done = AtomicBool::new(c.report.demos >= opts.episodes);
    let workers = opts.workers.clamp(1, max_attempts);
    let result = std::thread::scope(|scope| -> Result<(), CollectError> {
        let (tx, rx) = mpsc::channel::<(usize, AttemptResult)>();
        for id in 0..workers {
            let tx = tx.clone();
            let (job, next, done) = (&job, &next, &done);
            scope.spawn(move || attempt_loop(job, id, next, done, tx));
        }
        drop(tx);
        // Results in attempt order.
        let mut pending: BTreeMap<usize, AttemptResult> = BTreeMap::new();
        let mut next_to_take = c.report.attempts;
        let mut first_err: Option<CollectError> = None;
        for (a, r) in rx {
            pending.insert(a, r);
            while let Some(r) = pending.remove(&next_to_take) {
                next_to_take += 1;
                if done.load(Ordering::Relaxed) || first_err.is_some() {
                    continue;
                }
                match take_attempt(&mut c, r, opts, &staging, progress) {
                    Ok(finished) => {
                        if finished {
                            done.store(true, Ordering::Relaxed);
                        }
                    }
                    Err(e) => {
                        done.store(true, Ordering::Relaxed);
                        first_err = Some(e);
                    }
                }
            }
        }
        first_err.map_or(Ok(()), Err)
    });
    c.report.seconds = t0.elapsed().as_secs_f64();
    let unfinished = match result {
        Err(e) => Some(e),
        Ok(()) if stop.load(Ordering::Relaxed) && c.report.demos < opts.episodes => {
            Some(CollectError::Invalid(format!(
                "interrupted: task {task_id} ({name}) left unfinished"
            )))
        }
        Ok(()) => None,
    };
    finish_task(&job, c, file, unfinished, progress)
}

/// The task's state at its start: empty, or resumed from the demos of an interrupted run (the
/// `.partial` file) or of a finished file with fewer demos than asked, whose attempts go on
/// where they stopped.
fn start_task(
    job: &TaskJob,
    file: &Path,
    staging: &Path,
    progress: &dyn CollectProgress,
) -> Result<Collected, CollectError> {
    let mut c = Collected {
        report: TaskReport::unattempted(job.task_id, job.name, file, 0),
        writer: None,
        seeds: Vec::new(),
    };
    let partial = partial_file(file);
    let Some(source) = [partial.as_path(), file].into_iter().find(|p| p.exists()) else {
        return Ok(c);
    };
    let resumed = resume_from(source, job.opts, staging)?;
    c.report.attempts = resumed.attempts;
    c.report.expert_successes = resumed.expert_successes;
    c.report.replay_failures = resumed.replay_failures;
    c.report.demos = resumed.seeds.len();
    c.seeds = resumed.seeds;
    c.writer = Some(resumed.writer);
    progress.warn(&format!(
        "{}: resuming with its {} demos at attempt {} (seed {})",
        source.display(),
        c.report.demos,
        c.report.attempts,
        job.opts.seed.wrapping_add(c.report.attempts as u64) & 0xffff_ffff
    ));
    Ok(c)
}

/// One attempt thread: takes the next attempt number until the task is done, stopped or out of
/// attempts, and sends each result. A worker that dies or hangs is restarted and the attempt
/// retried once; a fatal error ends the thread after it is sent.
fn attempt_loop(
    job: &TaskJob,
    id: usize,
    next: &AtomicUsize,
    done: &AtomicBool,
    tx: mpsc::Sender<(usize, AttemptResult)>,
) {
    let opts = job.opts;
    let mut fresh: Option<Worker> = job.spare.lock().ok().and_then(|mut s| s.take());
    let mut w: Option<Worker> = None;
    loop {
        if done.load(Ordering::Relaxed) || job.stop.load(Ordering::Relaxed) {
            break;
        }
        let a = next.fetch_add(1, Ordering::SeqCst);
        if a >= job.max_attempts {
            break;
        }
        let mut r = None;
        for _try in 0..2 {
            let opened = match (w.take(), fresh.take()) {
                (Some(x), _) => Ok(x),
                (None, Some(mut x)) => x
                    .open_task(&opts.suite, job.task_id, opts.render, opts.seed)
                    .map(|_| x)
                    .map_err(CollectError::from),
                (None, None) => open_worker(job.setup, id, opts, job.task_id),
            };
            let mut worker = match opened {
                Ok(x) => x,
                Err(e) => {
                    r = Some(Err(e));
                    break;
                }
            };
            let out = run_attempt(&mut worker, job.setup, opts, job.task_id, a);
            let lost = matches!(&out, Err(CollectError::Sim(e)) if e.worker_lost());
            if !lost {
                w = Some(worker);
            }
            r = Some(out);
            if !lost {
                break;
            }
        }
        let r = r.unwrap_or_else(|| Err(CollectError::Invalid("attempt did not run".into())));
        let fatal = r.is_err();
        if tx.send((a, r)).is_err() || fatal {
            break;
        }
    }
    for w in [w, fresh].into_iter().flatten() {
        w.close();
    }
}

/// Counts one attempt's result (in attempt order) and writes its demo, if any, to the staging
/// file: whether the task is done (enough demos, or the expert gave up).
fn take_attempt(
    c: &mut Collected,
    r: AttemptResult,
    opts: &CollectOptions,
    staging: &Path,
    progress: &dyn CollectProgress,
) -> Result<bool, CollectError> {
    let (att, rec) = r?;
    c.report.attempts += 1;
    c.report.expert_s += att.expert_s;
    c.report.replay_s += att.replay_s;
    if att.expert_success {
        c.report.expert_successes += 1;
    }
    if att.replay_success == Some(false) {
        c.report.replay_failures += 1;
    }
    if let Some((mut record, attrs)) = rec {
        record.name = format!("demo_{}", c.report.demos);
        match c.writer.as_mut() {
            Some(w) => w.write_demo(&record)?,
            None => {
                let mut w = new_writer(staging, attrs)?;
                w.write_demo(&record)?;
                c.writer = Some(w);
            }
        }
        c.report.demos += 1;
        c.seeds.push(att.seed);
    }
    progress.attempt(&att, c.report.demos);
    Ok(c.report.demos >= opts.episodes || gives_up(&c.report))
}

/// Puts the task's demos in place: the finished file when complete; the `.partial` file that
/// the next run resumes from when `unfinished` (interrupted or failed), then that error.
fn finish_task(
    job: &TaskJob,
    c: Collected,
    file: &Path,
    unfinished: Option<CollectError>,
    progress: &dyn CollectProgress,
) -> Result<TaskReport, CollectError> {
    let (opts, task_id, name) = (job.opts, job.task_id, job.name);
    let Collected {
        report,
        writer,
        seeds,
    } = c;
    let info = |complete: bool| {
        json!({
            "generator": format!("fram-eval collect {}", env!("CARGO_PKG_VERSION")),
            "expert": "scripts/sim/expert.py (scripted pick-and-place, privileged object poses)",
            "suite": opts.suite,
            "task_id": task_id,
            "task_name": name,
            "starts": "seeded random resets (env.seed(seed); env.reset(); settle); never the benchmark's init states",
            "seed": opts.seed,
            "seeds": seeds,
            "attempts": report.attempts,
            "expert_successes": report.expert_successes,
            "replay_failures": report.replay_failures,
            "max_steps": opts.max_steps,
            "render": opts.render,
            "complete": complete,
        })
    };
    let partial = partial_file(file);
    if let Some(e) = unfinished {
        let Some(w) = writer.filter(|_| report.demos > 0) else {
            return Err(e);
        };
        let staged = w.finish()?;
        annotate(&staged, &info(false), &seeds)?;
        crate::util::fs::commit(&staged, &partial)
            .map_err(io(&partial, "keeping the demos collected so far"))?;
        return Err(CollectError::Invalid(format!(
            "{e}; its {} demos are kept in {} and the same command resumes from them",
            report.demos,
            partial.display()
        )));
    }
    match writer {
        Some(w) => {
            let staged = w.finish()?;
            annotate(&staged, &info(true), &seeds)?;
            crate::util::fs::commit(&staged, file)
                .map_err(io(file, "renaming the finished file into place"))?;
            if partial.exists() {
                std::fs::remove_file(&partial).map_err(io(
                    &partial,
                    "removing the resumed partial file (its demos are in the task file)",
                ))?;
            }
        }
        None if gives_up(&report) => progress.warn(&format!(
            "task {task_id} ({name}): the expert failed its first {} attempts, so it gave up on \
             the task (no file written); `scripts/sim/expert_sweep.py` shows which tasks it can do",
            report.attempts
        )),
        None => progress.warn(&format!(
            "task {task_id} ({name}): no successful demo in {} attempts; no file written",
            report.attempts
        )),
    }
    Ok(report)
}

/// Maps an I/O error on `path` to [`CollectError::Io`], saying what was being done.
fn io<'a>(
    path: &'a Path,
    action: &'static str,
) -> impl FnOnce(std::io::Error) -> CollectError + 'a {
    move |source| CollectError::Io {
        path: path.display().to_string(),
        action,
        source,
    }
}

/// Attempts without a single success after which a task is given up: the expert cannot do it
/// (a few seconds each, instead of all of `--max-attempts`).
pub const GIVE_UP_AFTER: usize = 10;

/// No success at all in the first [`GIVE_UP_AFTER`] attempts.
fn gives_up(r: &TaskReport) -> bool {
    r.expert_successes == 0 && r.attempts >= GIVE_UP_AFTER
}

/// Where an interrupted task's demos are kept: `OUT/<task_name>_demo.hdf5.partial` (not a
/// `.hdf5` name, so `fram-label` and `fram-train` never mistake it for a finished file).
pub fn partial_file(task_file: &Path) -> PathBuf {
    let mut s = task_file.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

/// A task file (or partial file) to go on from.
struct Resumed {
    writer: LiberoWriter,
    seeds: Vec<u64>,
    attempts: usize,
    expert_successes: usize,
    replay_failures: usize,
}

/// Opens a file an earlier `collect` wrote, checks that it was made with the same `--seed` and
/// `--render`, and copies its demos into a new staging writer.
fn resume_from(
    path: &Path,
    opts: &CollectOptions,
    staging: &Path,
) -> Result<Resumed, CollectError> {
    let f = LiberoFile::open(path)?;
    let shown = path.display();
    let info: Value = f
        .data_str_attr("collect")
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .ok_or_else(|| {
            CollectError::Invalid(format!(
                "{shown} has no data@collect record (not written by fram-eval collect): move it \
                 away or choose another --out"
            ))
        })?;
    let num = |k: &str| info.get(k).and_then(Value::as_u64);
    if let Some(s) = num("seed").filter(|s| *s != opts.seed) {
        return Err(CollectError::Invalid(format!(
            "{shown} was collected with --seed {s}; resume it with --seed {s} or move it away"
        )));
    }
    let seeds: Vec<u64> = info
        .get("seeds")
        .and_then(Value::as_array)
        .map(|a| a.iter().filter_map(Value::as_u64).collect())
        .unwrap_or_default();
    let names = f.demo_names();
    let attempts = num("attempts").map(|a| a as usize);
    let (Some(attempts), true) = (attempts, seeds.len() == names.len()) else {
        return Err(CollectError::Invalid(format!(
            "{shown}: data@collect lists {} seeds and no attempt count for {} demos; move the \
             file away to collect the task afresh",
            seeds.len(),
            names.len()
        )));
    };
    let mut attrs = Vec::new();
    for k in DATA_STR_ATTRS {
        attrs.push((k.to_string(), f.data_str_attr(k)?));
    }
    let mut writer = new_writer(staging, attrs)?;
    for (i, demo) in names.iter().enumerate() {
        let mut d = DemoRecord::read(&f, demo)?;
        if d.image_size != opts.render {
            return Err(CollectError::Invalid(format!(
                "{shown} holds {} px images; resume it with --render {} or move it away",
                d.image_size, d.image_size
            )));
        }
        d.name = format!("demo_{i}");
        writer.write_demo(&d)?;
    }
    Ok(Resumed {
        writer,
        seeds,
        attempts,
        expert_successes: num("expert_successes").unwrap_or(0) as usize,
        replay_failures: num("replay_failures").unwrap_or(0) as usize,
    })
}

fn new_writer(staging: &Path, attrs: Vec<(String, String)>) -> Result<LiberoWriter, CollectError> {
    if attrs.len() != DATA_STR_ATTRS.len() {
        return Err(CollectError::Invalid(
            "the EXPERT reply carried no dataset attributes".into(),
        ));
    }
    let mut attrs = attrs;
    attrs.push((
        OBS_ALIGNMENT_ATTR.to_string(),
        ObsAlignment::BeforeAction.as_str().to_string(),
    ));
    Ok(LiberoWriter::create(staging, &attrs)?)
}

/// Adds what the LIBERO writer does not know: `data@collect` (JSON) and each demo's `seed`.
fn annotate(path: &Path, info: &Value, seeds: &[u64]) -> Result<(), CollectError> {
    let ctx = Ctx::new(path);
    let f = hdf5::File::open_rw(path).map_err(|e| ctx.h5("/", e))?;
    let data = f.group("data").map_err(|e| ctx.h5("data", e))?;
    put_str(&data, &ctx, "collect", &info.to_string())?;
    for (i, seed) in seeds.iter().enumerate() {
        let path = format!("data/demo_{i}");
        let g = f.group(&path).map_err(|e| ctx.h5(&path, e))?;
        put_attr(&g, &ctx, "seed", &(*seed as i64))?;
    }
    drop(data);
    f.flush().map_err(|e| ctx.h5("/", e))?;
    // `util::fs::commit` syncs the file before the rename makes it visible.
    f.close().map_err(|e| ctx.h5("/", e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_files_are_named_like_libero_datasets() {
        assert_eq!(
            task_file(Path::new("/d"), "pick_up_x"),
            PathBuf::from("/d/pick_up_x_demo.hdf5")
        );
    }

    #[test]
    fn a_missing_file_has_no_demos() {
        let dir = tempfile::tempdir().expect("tmp");
        assert_eq!(
            existing_demos(&dir.path().join("x.hdf5")).expect("none"),
            None
        );
    }
}
