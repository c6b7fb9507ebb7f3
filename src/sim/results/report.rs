//! The [`Summary`] as text: the plain-text [`table`] `fram-eval` prints, `summary.md`
//! ([`markdown`]) and [`write_summary`] (both summaries, written atomically).
use super::*;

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
    match s.protocols.as_slice() {
        [] => {}
        [one] => v.push(format!("Protocol: {one}.")),
        many => v.push(format!(
            "WARNING: the records mix evaluation protocols ({}); their success rates are not \
             comparable with one another or with any one project's.",
            many.join(", ")
        )),
    }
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

/// Writes `dir/summary.json` and `dir/summary.md`, each atomically (creating `dir` if needed).
pub fn write_summary(dir: &Path, summary: &Summary) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_err(dir, "create the output directory"))?;
    let json_path = dir.join(SUMMARY_JSON);
    let mut json = serde_json::to_string_pretty(summary)
        .map_err(|e| io_err(&json_path, "serialise the summary")(std::io::Error::other(e)))?;
    json.push('\n');
    write_atomic(&json_path, json.as_bytes())?;
    write_atomic(&dir.join(SUMMARY_MD), markdown(summary).as_bytes())
}
