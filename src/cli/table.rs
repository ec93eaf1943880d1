//! `hdmi report table ROOT_OR_REPORT...`: the paper's Table 3 layout over the locomotion jobs'
//! reports. Each report (a `report.json`, or every `jobs/*/tasks/report/report.json` under a run
//! root) gives one task's row: our HDMI, DD-style and BC test scores (over planning seeds; for a
//! family with variants, the member chosen on the validation split), beside the paper's Diffuser,
//! DD and HDMI columns for that D4RL dataset, then the average over the tasks present and the
//! issue's bars.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use serde_json::Value;

/// `hdmi report table`.
#[derive(Args)]
pub struct TableArgs {
    /// `report.json` files, or run roots whose jobs' reports are read.
    #[arg(required = true)]
    pub paths: Vec<PathBuf>,
}

/// The nine tasks of the paper's Table 3, in its order.
const TASKS: [&str; 9] = [
    "halfcheetah-medium-expert-v2",
    "hopper-medium-expert-v2",
    "walker2d-medium-expert-v2",
    "halfcheetah-medium-v2",
    "hopper-medium-v2",
    "walker2d-medium-v2",
    "halfcheetah-medium-replay-v2",
    "hopper-medium-replay-v2",
    "walker2d-medium-replay-v2",
];

/// Our columns: the report row families they read.
const OURS: [&str; 3] = ["BC", "DD-style", "HDMI"];

/// Runs the command: prints the table.
pub fn run(args: TableArgs) -> anyhow::Result<()> {
    let mut reports = Vec::new();
    for path in &args.paths {
        reports.extend(report_files(path)?);
    }
    let mut by_task: BTreeMap<String, (PathBuf, Value)> = BTreeMap::new();
    for file in reports {
        let text = std::fs::read_to_string(&file)
            .with_context(|| format!("reading {}", file.display()))?;
        let report: Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a report.json", file.display()))?;
        let env = report["env"].as_str().unwrap_or_default().to_owned();
        if TASKS.contains(&env.as_str()) {
            // A later report of the same task (a newer job) replaces an earlier one.
            by_task.insert(env, (file, report));
        }
    }
    if by_task.is_empty() {
        anyhow::bail!("no report of a D4RL locomotion task (Table 3's nine) under the given paths");
    }
    print!("{}", table(&by_task));
    Ok(())
}

/// `path` itself if it is a file, else every `jobs/*/tasks/report/report.json` under it.
fn report_files(path: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if path.is_file() {
        return Ok(vec![path.to_owned()]);
    }
    let jobs = path.join("jobs");
    let entries = std::fs::read_dir(&jobs)
        .with_context(|| format!("{} has no jobs folder", path.display()))?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| Some(e.ok()?.path().join("tasks/report/report.json")))
        .filter(|f| f.is_file())
        .collect();
    files.sort();
    Ok(files)
}

/// A family's test score: the member chosen on validation, else the main row itself; over
/// planning seeds where it has several.
fn score(report: &Value, family: &str) -> Option<(f64, f64, String)> {
    let chosen = report["chosen_on_validation"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|c| c["family"] == family && c["protocol"] == "reward");
    if let Some(c) = chosen {
        let mean = c["test_mean"].as_f64()?;
        let stderr = c["test_stderr"].as_f64().unwrap_or(f64::NAN);
        return Some((mean, stderr, c["row"].as_str().unwrap_or(family).to_owned()));
    }
    let row = report["scores"]
        .as_array()?
        .iter()
        .find(|r| r["row"] == family && r["protocol"] == "reward" && r["split"] == "test")?;
    let seeds = &row["planning_seeds"];
    let (mean, stderr) = if seeds.is_object() {
        (seeds["mean"].as_f64()?, seeds["stderr"].as_f64().unwrap_or(f64::NAN))
    } else {
        (row["mean"].as_f64()?, row["stderr"].as_f64().unwrap_or(f64::NAN))
    };
    Some((mean, stderr, family.to_owned()))
}

fn cell(v: Option<(f64, f64)>) -> String {
    match v {
        Some((m, e)) if e.is_nan() => format!("{m:.1}"),
        Some((m, e)) => format!("{m:.1} ± {e:.1}"),
        None => "—".to_owned(),
    }
}

/// The Markdown table.
fn table(by_task: &BTreeMap<String, (PathBuf, Value)>) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "| Task | BC (ours) | DD-style (ours) | HDMI (ours) | Diffuser (paper) | DD (paper) | HDMI (paper) | Report |\n\
         |---|---|---|---|---|---|---|---|"
    );
    let mut sums = [0.0f64; 3];
    let mut published_sums = [0.0f64; 3];
    let (mut hdmi_vs_dd, mut hdmi_vs_bc, mut n) = (0, 0, 0);
    for task in TASKS {
        let Some((file, report)) = by_task.get(task) else {
            let _ = writeln!(s, "| {task} | — | — | — | — | — | — | not run |");
            continue;
        };
        let ours: Vec<Option<(f64, f64, String)>> = OURS.iter().map(|f| score(report, f)).collect();
        let published: Vec<Option<(f64, f64)>> = report["published"]["rows"]
            .as_array()
            .and_then(|rows| rows.first())
            .map(|p| {
                ["diffuser", "decision_diffuser", "hdmi"]
                    .iter()
                    .map(|k| {
                        let v = p[*k].as_array()?;
                        Some((v.first()?.as_f64()?, v.get(1)?.as_f64().unwrap_or(f64::NAN)))
                    })
                    .collect()
            })
            .unwrap_or_else(|| vec![None; 3]);
        let mut cells: Vec<String> = Vec::new();
        for o in &ours {
            cells.push(match o {
                Some((m, e, row)) if OURS.contains(&row.as_str()) => cell(Some((*m, *e))),
                Some((m, e, row)) => format!("{} ({row})", cell(Some((*m, *e)))),
                None => "—".to_owned(),
            });
        }
        cells.extend(published.iter().map(|p| cell(*p)));
        let _ = writeln!(s, "| {task} | {} | {} |", cells.join(" | "), file.display());
        if let [Some(bc), Some(dd), Some(hdmi)] = [&ours[0], &ours[1], &ours[2]] {
            n += 1;
            for (sum, v) in sums.iter_mut().zip([bc.0, dd.0, hdmi.0]) {
                *sum += v;
            }
            for (sum, p) in published_sums.iter_mut().zip(&published) {
                *sum += p.map_or(f64::NAN, |p| p.0);
            }
            hdmi_vs_dd += usize::from(hdmi.0 >= dd.0);
            hdmi_vs_bc += usize::from(hdmi.0 > bc.0);
        }
    }
    if n > 0 {
        let avg = |x: f64| format!("{:.1}", x / n as f64);
        let _ = writeln!(
            s,
            "| average over the {n} tasks with all three rows | {} | {} | {} | {} | {} | {} | |",
            avg(sums[0]),
            avg(sums[1]),
            avg(sums[2]),
            avg(published_sums[0]),
            avg(published_sums[1]),
            avg(published_sums[2])
        );
        let _ = writeln!(
            s,
            "\nBars (issue 25, on our regenerated datasets): HDMI at least matches DD-style on \
             {hdmi_vs_dd} of {n} tasks (bar: 6 of 9), beats BC on {hdmi_vs_bc} of {n} (bar: all \
             9); HDMI's average {} (bar: ≥ 75 over the nine; the paper's 82.6).",
            avg(sums[2])
        );
    }
    let _ = writeln!(
        s,
        "\nOurs: 100 × D4RL-normalized return on each report's test split, mean ± standard error \
         over planning seeds; a family with variants gives the member chosen on the validation \
         split (named beside its score). The paper's columns are quoted from its Table 3 \
         (reference/locomotion.md §1), made on D4RL's own files; ours are made on datasets \
         regenerated by D4RL's recipe."
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn the_table_sets_our_rows_beside_the_papers_and_counts_the_bars() {
        let report = |hdmi: f64, dd: f64, bc: f64| {
            json!({
                "env": "hopper-medium-v2",
                "scores": [
                    { "row": "BC", "protocol": "reward", "split": "test", "mean": bc, "stderr": 1.0 },
                    { "row": "DD-style", "protocol": "reward", "split": "test", "mean": 0.0,
                      "planning_seeds": { "mean": dd, "stderr": 2.0 } },
                    { "row": "HDMI", "protocol": "reward", "split": "test", "mean": 0.0 },
                ],
                "chosen_on_validation": [
                    { "family": "HDMI", "protocol": "reward", "row": "HDMI (w16)",
                      "test_mean": hdmi, "test_stderr": 3.0 },
                ],
                "published": { "rows": [
                    { "diffuser": [58.5, null], "decision_diffuser": [79.3, 3.6], "hdmi": [76.4, 2.6] },
                ] },
            })
        };
        let mut by_task = BTreeMap::new();
        by_task.insert("hopper-medium-v2".to_owned(), ("r.json".into(), report(70.0, 60.0, 50.0)));
        let t = table(&by_task);
        assert!(
            t.contains(
                "| hopper-medium-v2 | 50.0 ± 1.0 | 60.0 ± 2.0 | 70.0 ± 3.0 (HDMI (w16)) | 58.5 | \
                 79.3 ± 3.6 | 76.4 ± 2.6 | r.json |"
            ),
            "{t}"
        );
        assert!(t.contains("| walker2d-medium-v2 | — |"), "{t}");
        assert!(t.contains("DD-style on 1 of 1 tasks"), "{t}");
        assert!(t.contains("beats BC on 1 of 1"), "{t}");
        // HDMI under DD-style and BC: neither bar counts it.
        by_task.insert("hopper-medium-v2".to_owned(), ("r.json".into(), report(40.0, 60.0, 50.0)));
        let t = table(&by_task);
        assert!(t.contains("DD-style on 0 of 1") && t.contains("beats BC on 0 of 1"), "{t}");
    }
}
