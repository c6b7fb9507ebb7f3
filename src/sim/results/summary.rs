//! Counting episodes into a [`Summary`]: per task, per suite, the paper's average over suites,
//! LIBERO-Plus categories, where the time went, with Wilson score intervals.
use super::*;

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
    /// The evaluation protocols of the records (`fram-eval --protocol`), sorted; more than one
    /// means the numbers above are not comparable with any one project's.
    #[serde(default)]
    pub protocols: Vec<String>,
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
        protocols: records
            .iter()
            .map(|r| r.protocol.clone())
            .collect::<BTreeSet<String>>()
            .into_iter()
            .collect(),
    }
}
