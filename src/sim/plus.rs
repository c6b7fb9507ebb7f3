//! LIBERO-Plus (10,030 perturbed variants of the four LIBERO suites, one trial each): its task
//! list (asked from a worker of the LIBERO-Plus venv) and its own task classification file, which
//! assigns every task one of the seven perturbation categories of the paper's Table II.
//!
//! The classification file is `libero/libero/benchmark/task_classification.json` of the
//! LIBERO-Plus repository: `{suite: [{"id": 1-based task id, "name": task name, "category": …,
//! …}, …], …}`. Tasks are matched by name (ids as a cross-check).
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::results::EpisodeKey;

/// The suites LIBERO-Plus perturbs.
pub const PLUS_SUITES: [&str; 4] = [
    "libero_spatial",
    "libero_object",
    "libero_goal",
    "libero_10",
];

/// LIBERO-Plus's camera size (its fog noise needs exactly 256 px, glass blur at least 224).
pub const PLUS_IMAGE_SIZE: usize = 256;

#[derive(Debug, thiserror::Error)]
pub enum PlusError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {reason}", path.display())]
    Format { path: PathBuf, reason: String },
    #[error("{0}")]
    Tasks(String),
    #[error("--plus-suites: {0:?} is not a LIBERO-Plus suite ({list})", list = PLUS_SUITES.join(", "))]
    UnknownSuite(String),
    #[error("listing LIBERO-Plus tasks: {0}")]
    Worker(#[from] crate::sim::worker::SimWorkerError),
}

/// One LIBERO-Plus task as the worker's LIST reports it.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct PlusTask {
    pub suite: String,
    /// 0-based, in the benchmark's official order (task_order_index 0).
    pub task_id: usize,
    pub name: String,
    /// The benchmark's `task.language` verbatim (for most LIBERO-Plus tasks the file name in
    /// words, perturbation tail included).
    #[serde(default)]
    pub language: String,
    /// `language` without the perturbation tail (the Language Instructions tasks keep their
    /// rewritten instruction): what the policy is given.
    #[serde(default)]
    pub instruction: Option<String>,
    #[serde(default)]
    pub perturbation: Option<Perturbation>,
}

/// The perturbation the worker parsed from the task name.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct Perturbation {
    pub category: Option<String>,
}

impl PlusTask {
    /// The instruction given to the policy.
    pub fn policy_instruction(&self) -> &str {
        self.instruction.as_deref().unwrap_or(&self.language)
    }
}

/// The per-task perturbation categories.
#[derive(Debug, Clone, Default)]
pub struct Classification {
    /// (suite, task name) → category.
    by_name: HashMap<(String, String), String>,
    /// (suite, 0-based id) → category.
    by_id: HashMap<(String, usize), String>,
}

impl Classification {
    pub fn load(path: &Path) -> Result<Self, PlusError> {
        let text = std::fs::read_to_string(path).map_err(|source| PlusError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text).map_err(|reason| PlusError::Format {
            path: path.to_path_buf(),
            reason,
        })
    }

    fn parse(text: &str) -> Result<Self, String> {
        let v: Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
        let obj = v
            .as_object()
            .ok_or("expected a JSON object {suite: [tasks]}")?;
        let mut c = Classification::default();
        for (suite, rows) in obj {
            let rows = rows
                .as_array()
                .ok_or_else(|| format!("{suite}: expected a list of tasks"))?;
            for (i, row) in rows.iter().enumerate() {
                let field = |k: &str| row.get(k);
                let category = field("category")
                    .and_then(Value::as_str)
                    .ok_or_else(|| format!("{suite}[{i}]: no string \"category\""))?;
                let name = field("name").and_then(Value::as_str);
                let id = field("id").and_then(Value::as_u64);
                if name.is_none() && id.is_none() {
                    return Err(format!("{suite}[{i}]: needs \"name\" or \"id\""));
                }
                if let Some(id) = id {
                    if id == 0 {
                        return Err(format!("{suite}[{i}]: ids are 1-based, got 0"));
                    }
                    c.by_id
                        .insert((suite.clone(), id as usize - 1), category.to_owned());
                }
                if let Some(n) = name {
                    c.by_name
                        .insert((suite.clone(), n.to_owned()), category.to_owned());
                }
            }
        }
        if c.by_id.is_empty() && c.by_name.is_empty() {
            return Err("no tasks".into());
        }
        Ok(c)
    }

    /// The category of a task: by name, else by id.
    pub fn category(&self, task: &PlusTask) -> Option<&str> {
        self.by_name
            .get(&(task.suite.clone(), task.name.clone()))
            .or_else(|| self.by_id.get(&(task.suite.clone(), task.task_id)))
            .map(String::as_str)
    }
}

/// Something per (suite, task id).
pub type PerTask = HashMap<(String, usize), String>;

/// A LIBERO-Plus run: one trial (init state 0) per task, with each task's category and
/// instruction.
#[derive(Debug, Clone, Default)]
pub struct PlusEpisodes {
    pub keys: Vec<EpisodeKey>,
    pub categories: PerTask,
    pub instructions: PerTask,
    pub names: PerTask,
}

/// The episodes of a LIBERO-Plus run from the simulator: the tasks of `suites` (all of
/// `PLUS_SUITES` when `None`) as one worker lists them, only `task_ids` when given, with their
/// categories as `episodes` gives them.
pub fn list_episodes(
    setup: &crate::sim::worker::WorkerSetup,
    suites: Option<&[String]>,
    task_ids: Option<&[usize]>,
    classes: Option<&Classification>,
) -> Result<PlusEpisodes, PlusError> {
    let suites: Vec<&str> = match suites {
        Some(list) => {
            if let Some(bad) = list.iter().find(|s| !PLUS_SUITES.contains(&s.as_str())) {
                return Err(PlusError::UnknownSuite(bad.clone()));
            }
            list.iter().map(String::as_str).collect()
        }
        None => PLUS_SUITES.to_vec(),
    };
    let mut w = crate::sim::worker::Worker::spawn(setup, 0)?;
    let tasks = w.list_tasks(&suites);
    w.close();
    let mut tasks = tasks?;
    if let Some(ids) = task_ids {
        tasks.retain(|t| ids.contains(&t.task_id));
    }
    episodes(&tasks, classes)
}

/// The episodes of a LIBERO-Plus run. Categories come from the official classification file when
/// given, else from the perturbation the worker parsed from each task name. A task without a
/// category is an error naming the first few.
pub fn episodes(
    tasks: &[PlusTask],
    classes: Option<&Classification>,
) -> Result<PlusEpisodes, PlusError> {
    let mut out = PlusEpisodes::default();
    let mut unknown = Vec::new();
    for t in tasks {
        let category = match classes {
            Some(c) => c.category(t),
            None => t.perturbation.as_ref().and_then(|p| p.category.as_deref()),
        };
        match category {
            Some(c) => {
                let id = (t.suite.clone(), t.task_id);
                out.categories.insert(id.clone(), c.to_owned());
                out.instructions
                    .insert(id.clone(), t.policy_instruction().to_owned());
                out.names.insert(id, t.name.clone());
                out.keys.push(EpisodeKey {
                    suite: t.suite.clone(),
                    task_id: t.task_id,
                    init_state: 0,
                });
            }
            None => unknown.push(format!("{} {} ({})", t.suite, t.task_id, t.name)),
        }
    }
    if !unknown.is_empty() {
        return Err(PlusError::Tasks(format!(
            "{} LIBERO-Plus tasks have no category ({}), e.g. {}",
            unknown.len(),
            if classes.is_some() {
                "not in the classification file"
            } else {
                "none could be parsed from the name"
            },
            unknown[..unknown.len().min(3)].join("; ")
        )));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn task(suite: &str, id: usize, name: &str) -> PlusTask {
        PlusTask {
            suite: suite.into(),
            task_id: id,
            name: name.into(),
            language: format!("{name} in words"),
            instruction: None,
            perturbation: None,
        }
    }

    #[test]
    fn classification_matches_by_name_then_id() {
        let c = Classification::parse(
            r#"{"libero_spatial": [
                {"id": 1, "name": "pick_a_view_0_0_100_0_0_initstate_1", "category": "Camera Viewpoints", "difficulty_level": 2},
                {"id": 2, "category": "Light Conditions"}],
               "libero_goal": [{"id": 1, "name": "open_it_language_3", "category": "Language Instructions"}]}"#,
        )
        .expect("parse");
        let t = task("libero_spatial", 0, "pick_a_view_0_0_100_0_0_initstate_1");
        assert_eq!(c.category(&t), Some("Camera Viewpoints"));
        assert_eq!(
            c.category(&task("libero_spatial", 1, "whatever")),
            Some("Light Conditions")
        );
        // The same name in another suite is another task.
        assert_eq!(
            c.category(&task("libero_object", 5, "open_it_language_3")),
            None
        );
        let mut goal = task("libero_goal", 0, "open_it_language_3");
        goal.instruction = Some("open it please".into());
        let e = episodes(&[t, goal], Some(&c)).expect("episodes");
        assert_eq!(e.keys.len(), 2);
        assert!(e.keys.iter().all(|k| k.init_state == 0));
        let goal_id = ("libero_goal".to_string(), 0);
        assert_eq!(e.categories[&goal_id], "Language Instructions");
        assert_eq!(e.instructions[&goal_id], "open it please");
        let spatial_id = ("libero_spatial".to_string(), 0);
        assert_eq!(
            e.instructions[&spatial_id],
            "pick_a_view_0_0_100_0_0_initstate_1 in words"
        );
        let err = episodes(&[task("libero_10", 7, "nope")], Some(&c)).expect_err("unknown");
        assert!(err.to_string().contains("libero_10 7 (nope)"), "{err}");
    }

    #[test]
    fn without_the_file_categories_come_from_the_parsed_name() {
        let mut t = task("libero_object", 3, "pick_x_light_2");
        t.perturbation = Some(Perturbation {
            category: Some("Light Conditions".into()),
        });
        let e = episodes(&[t], None).expect("episodes");
        assert_eq!(
            e.categories[&("libero_object".to_string(), 3)],
            "Light Conditions"
        );
        let err = episodes(&[task("libero_object", 4, "odd")], None).expect_err("no category");
        assert!(err.to_string().contains("parsed from the name"), "{err}");
    }

    #[test]
    fn malformed_classification_files_are_rejected() {
        for (text, why) in [
            ("[]", "object"),
            (r#"{"libero_spatial": 3}"#, "list"),
            (r#"{"libero_spatial": [{"id": 1}]}"#, "category"),
            (
                r#"{"libero_spatial": [{"category": "Sensor Noise"}]}"#,
                "name",
            ),
            (
                r#"{"libero_spatial": [{"id": 0, "category": "Sensor Noise"}]}"#,
                "1-based",
            ),
            ("{}", "no tasks"),
        ] {
            let err = Classification::parse(text).expect_err(text);
            assert!(err.contains(why), "{text}: {err}");
        }
    }
}
