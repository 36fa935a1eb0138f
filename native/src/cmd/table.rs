//! `dexdeform table`: the paper's Table 1 with our numbers beside it. Reads the `eval_<method>_<task>.json`
//! files that `dexdeform eval` writes (in the folders given, searched three levels deep) and writes
//! `table1.md`, `table1.json` and one bar chart per task (`table1_<task>.png`: the paper's bar and ours
//! for every method, normalized improvement on a 0–1 axis, error bars one standard deviation).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// A mean ± std pair.
pub type MeanStd = (f64, f64);

/// The paper's Table 1 (Li et al., ICLR 2023): normalized improvement, mean ± std over 5 goals; the
/// columns Folding, Rope, Bun, Dumpling, Wrap, Flip; `None` where the paper has no number (Skill-Only
/// on Wrap and Flip). PPO and DAPG are not run here (they need an RL stack outside this repository's
/// CI); their rows are the paper's alone.
pub const PAPER: [(&str, [Option<MeanStd>; 6]); 6] = [
    (
        "trajopt",
        [
            Some((0.032, 0.061)),
            Some((0.079, 0.026)),
            Some((0.0, 0.0)),
            Some((0.0, 0.0)),
            Some((0.0, 0.0)),
            Some((0.195, 0.275)),
        ],
    ),
    (
        "ppo",
        [
            Some((0.361, 0.173)),
            Some((0.460, 0.257)),
            Some((0.069, 0.117)),
            Some((0.0, 0.0)),
            Some((0.0, 0.0)),
            Some((0.223, 0.328)),
        ],
    ),
    (
        "dapg",
        [
            Some((0.538, 0.308)),
            Some((0.246, 0.626)),
            Some((0.460, 0.079)),
            Some((0.0, 0.0)),
            Some((0.0, 0.0)),
            Some((0.0, 0.0)),
        ],
    ),
    (
        "bc",
        [
            Some((0.685, 0.388)),
            Some((0.557, 0.377)),
            Some((0.379, 0.258)),
            Some((0.506, 0.314)),
            Some((0.134, 0.595)),
            Some((0.253, 0.359)),
        ],
    ),
    (
        "skill-only",
        [Some((0.908, 0.058)), Some((0.914, 0.023)), Some((0.820, 0.008)), Some((0.725, 0.244)), None, None],
    ),
    (
        "dexdeform",
        [
            Some((0.970, 0.021)),
            Some((0.972, 0.010)),
            Some((0.874, 0.078)),
            Some((0.888, 0.055)),
            Some((0.845, 0.050)),
            Some((0.842, 0.057)),
        ],
    ),
];

/// The paper's task columns, by our task names.
pub const TASKS: [&str; 6] = ["folding", "rope", "bun", "dumpling", "wrap", "flip"];

/// Rows of the table, in the paper's order with ours inserted where they belong (NN-TrajOpt and the
/// contact variant of TrajOpt are ours; the paper reports NN-TrajOpt only in its ablations).
pub const ROWS: [(&str, &str); 8] = [
    ("trajopt", "TrajOpt"),
    ("trajopt-contact", "TrajOpt + contact (ours)"),
    ("ppo", "PPO"),
    ("dapg", "DAPG"),
    ("bc", "BC"),
    ("nn-trajopt", "NN-TrajOpt"),
    ("skill-only", "Skill-Only"),
    ("dexdeform", "DexDeform"),
];

/// The paper's number for `method` on `task`, if it has one.
pub fn paper(method: &str, task: &str) -> Option<MeanStd> {
    let col = TASKS.iter().position(|t| *t == task)?;
    PAPER.iter().find(|(m, _)| *m == method).and_then(|(_, r)| r[col])
}

/// Arguments of `dexdeform table`.
#[derive(clap::Args)]
pub struct Args {
    /// Folders holding `eval_<method>_<task>.json` files (searched three levels deep).
    #[arg(long, num_args = 1.., required = true)]
    pub results: Vec<PathBuf>,
    /// Output folder (`table1.md`, `table1.json`, `table1_<task>.png`).
    #[arg(short, long)]
    pub output: PathBuf,
}

/// One of our results.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Ours {
    /// Mean normalized improvement.
    pub mean: f64,
    /// Its standard deviation over goals.
    pub std: f64,
    /// Per goal.
    pub per_goal: Vec<f64>,
    /// The evaluation's settings (particles, steps, planner, refinement, model).
    pub settings: serde_json::Value,
    /// Seconds over all goals.
    pub wall_s: f64,
    /// Commit the evaluation ran at.
    pub git_commit: String,
    /// The file it was read from.
    pub file: PathBuf,
}

fn find(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<()> {
    let entries = std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?;
    let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    paths.sort();
    for p in paths {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        if p.is_dir() && depth > 0 {
            find(&p, depth - 1, out)?;
        } else if name.starts_with("eval_") && name.ends_with(".json") {
            out.push(p);
        }
    }
    Ok(())
}

/// Read every evaluation under `dirs`: (task, method) → ours. Two files for the same pair are an
/// error naming both.
pub fn collect(dirs: &[PathBuf]) -> Result<BTreeMap<(String, String), Ours>> {
    let mut files = Vec::new();
    for d in dirs {
        find(d, 3, &mut files)?;
    }
    let mut out: BTreeMap<(String, String), Ours> = BTreeMap::new();
    for f in files {
        let bytes = std::fs::read(&f).with_context(|| format!("reading {}", f.display()))?;
        let v: serde_json::Value =
            serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", f.display()))?;
        let field = |k: &str| v.get(k).with_context(|| format!("{}: no {k:?}", f.display()));
        let task =
            field("task")?.as_str().with_context(|| format!("{}: task is not a string", f.display()))?;
        let method =
            field("method")?.as_str().with_context(|| format!("{}: method is not a string", f.display()))?;
        let ni = field("normalized_improvement")?;
        let num = |k: &str| {
            ni.get(k)
                .and_then(|x| x.as_f64())
                .with_context(|| format!("{}: normalized_improvement.{k} is not a number", f.display()))
        };
        let per_goal: Vec<f64> = ni
            .get("per_goal")
            .and_then(|p| p.as_array())
            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            .unwrap_or_default();
        let ours = Ours {
            mean: num("mean")?,
            std: num("std")?,
            per_goal,
            settings: v.get("settings").cloned().unwrap_or_default(),
            wall_s: v.get("wall_s").and_then(|x| x.as_f64()).unwrap_or(f64::NAN),
            git_commit: v.get("git_commit").and_then(|x| x.as_str()).unwrap_or("unknown").to_string(),
            file: f.clone(),
        };
        if let Some(prev) = out.get(&(task.to_string(), method.to_string())) {
            bail!("two results for {method} on {task}: {} and {}", prev.file.display(), f.display());
        }
        out.insert((task.to_string(), method.to_string()), ours);
    }
    Ok(out)
}

fn cell(v: Option<MeanStd>) -> String {
    v.map_or("–".into(), |(m, s)| format!("{m:.3} ± {s:.3}"))
}

/// The settings of one result in a line: particles, steps, planner and refinement.
fn settings_line(o: &Ours) -> String {
    let s = &o.settings;
    let mut parts = vec![format!(
        "{} particles scored, {} steps",
        s["particles"].as_u64().map_or("?".into(), |p| p.to_string()),
        s["steps"].as_u64().map_or("?".into(), |p| p.to_string())
    )];
    if let Some(p) = s.get("planner").filter(|p| !p.is_null() && p["whole_horizon"].as_bool() == Some(true)) {
        parts.push(format!(
            "planner: one plan over the whole horizon, J = {} candidates (the skill library's sequences and \
             N(0, I) draws), {} Adam iterations on the latent objective, {}",
            p["plan"]["candidates"],
            p["plan"]["iterations"],
            if p["select_skills"].as_u64().unwrap_or(0) > 0 {
                "every candidate simulated to the end and the nearest to the goal executed"
            } else {
                "the candidate of lowest latent objective executed"
            }
        ));
    } else if let Some(p) = s.get("planner").filter(|p| !p.is_null()) {
        parts.push(format!(
            "planner J = {}, {} skills, {} executed per plan, {} + {} re-plan Adam iterations at most, tolerance {}",
            p["plan"]["candidates"],
            p["plan"]["skills"],
            p["execute"],
            p["plan"]["iterations"],
            p["replan_iterations"],
            p["plan"]["tolerance"]
        ));
    }
    if let Some(r) = s.get("refinement").filter(|r| !r.is_null()) {
        parts.push(format!(
            "refinement {} Adam iterations at lr {}, gradients at {} particles per object, loss on {} points",
            r["iterations"],
            // Stored as f32 widened to f64: printed at f32 precision (0.01, not 0.009999999776482582).
            r["lr"].as_f64().map_or("?".into(), |v| (v as f32).to_string()),
            r["particles"].as_u64().map_or("all".into(), |p| p.to_string()),
            r["loss_points"]
        ));
    }
    parts.push(format!("{:.0} s", o.wall_s));
    parts.join("; ")
}

/// Write the table files; returns the markdown.
pub fn write(results: &BTreeMap<(String, String), Ours>, out: &Path) -> Result<String> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let tasks: Vec<&str> = TASKS.iter().copied().filter(|t| results.keys().any(|(rt, _)| rt == t)).collect();
    if tasks.is_empty() {
        bail!("no evaluation of a Table 1 task found");
    }
    let mut md =
        String::from("Normalized improvement of the Sinkhorn distance, mean ± std over the held-out goals: ");
    md.push_str("**ours** / the paper's (Li et al., ICLR 2023, Table 1).\n\n| method |");
    for t in &tasks {
        md.push_str(&format!(" {t} |"));
    }
    md.push_str("\n|---|");
    md.push_str(&"---|".repeat(tasks.len()));
    md.push('\n');
    let mut json = serde_json::Map::new();
    for (key, name) in ROWS {
        let cells: Vec<(Option<&Ours>, Option<MeanStd>)> =
            tasks.iter().map(|t| (results.get(&(t.to_string(), key.to_string())), paper(key, t))).collect();
        if cells.iter().all(|(o, p)| o.is_none() && p.is_none()) {
            continue;
        }
        md.push_str(&format!("| {name} |"));
        for (o, p) in &cells {
            let ours = o.map_or("–".to_string(), |o| format!("**{:.3} ± {:.3}**", o.mean, o.std));
            md.push_str(&format!(" {ours} / {} |", cell(*p)));
        }
        md.push('\n');
    }
    md.push_str("\nSettings of our numbers (every reduced setting is here):\n\n");
    for t in &tasks {
        let mut row = serde_json::Map::new();
        for (key, name) in ROWS {
            let o = results.get(&(t.to_string(), key.to_string()));
            if let Some(o) = o {
                md.push_str(&format!(
                    "- {t}, {name}: {} (commit {}, {})\n",
                    settings_line(o),
                    o.git_commit,
                    o.file.display()
                ));
            }
            if o.is_some() || paper(key, t).is_some() {
                row.insert(
                    key.to_string(),
                    serde_json::json!({
                        "ours": o,
                        "paper": paper(key, t).map(|(m, s)| serde_json::json!({ "mean": m, "std": s })),
                    }),
                );
            }
        }
        json.insert(t.to_string(), serde_json::Value::Object(row));
        chart(t, results, &out.join(format!("table1_{t}.png")))?;
    }
    md.push_str("\nBar charts: `table1_<task>.png` (grey: the paper; blue: ours; error bars ± one std).\n");
    crate::util::write_atomic(&out.join("table1.md"), md.as_bytes())?;
    let j = serde_json::json!({ "tasks": json, "git_commit": super::protocol::git_commit() });
    crate::util::write_atomic(&out.join("table1.json"), &serde_json::to_vec_pretty(&j)?)?;
    Ok(md)
}

fn chart(task: &str, results: &BTreeMap<(String, String), Ours>, path: &Path) -> Result<()> {
    let short = |k: &str| match k {
        "trajopt" => "TRAJOPT",
        "trajopt-contact" => "TO+C",
        "ppo" => "PPO",
        "dapg" => "DAPG",
        "bc" => "BC",
        "nn-trajopt" => "NN-TO",
        "skill-only" => "SKILL",
        _ => "DEXDEF",
    };
    let groups: Vec<crate::picture::BarGroup<'_>> = ROWS
        .iter()
        .filter_map(|(k, _)| {
            let ours = results.get(&(task.to_string(), k.to_string())).map(|o| (o.mean, o.std));
            let p = paper(k, task);
            (ours.is_some() || p.is_some())
                .then(|| crate::picture::BarGroup { label: short(k), bars: vec![p, ours] })
        })
        .collect();
    let title = format!("{} NORMALIZED IMPROVEMENT: PAPER (GREY), OURS (BLUE)", task.to_uppercase());
    let img = crate::picture::bar_chart(&title, &groups, &[[150, 150, 150], [40, 90, 200]], 1.0, 720, 360);
    crate::util::write_atomic(path, &crate::picture::png_bytes(&img)?)
}

/// Run `dexdeform table`.
pub fn run(a: Args) -> Result<()> {
    let r = collect(&a.results)?;
    let md = write(&r, &a.output)?;
    println!("{md}");
    println!("wrote {}/table1.md, table1.json and table1_<task>.png", a.output.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eval_file(dir: &Path, task: &str, method: &str, per_goal: &[f64]) {
        let (m, s) = super::super::eval::mean_std(per_goal);
        let v = serde_json::json!({
            "task": task, "method": method,
            "normalized_improvement": { "mean": m, "std": s, "per_goal": per_goal },
            "settings": { "particles": 300, "steps": 20, "planner": null, "refinement": null },
            "wall_s": 1.5, "git_commit": "abc",
        });
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(format!("eval_{method}_{task}.json")), serde_json::to_vec(&v).unwrap())
            .unwrap();
    }

    #[test]
    fn the_settings_line_names_the_planner_that_ran() {
        let ours = |planner: serde_json::Value| Ours {
            mean: 0.5,
            std: 0.0,
            per_goal: vec![0.5],
            settings: serde_json::json!({ "particles": 300, "steps": 20, "planner": planner }),
            wall_s: 1.0,
            git_commit: "abc".into(),
            file: PathBuf::from("x.json"),
        };
        let cfg = |whole: bool| {
            let mut c = serde_json::to_value(dexdeform_core::plan::ClosedLoopConfig::default()).unwrap();
            c["whole_horizon"] = serde_json::json!(whole);
            c
        };
        let whole = settings_line(&ours(cfg(true)));
        assert!(
            whole.contains("one plan over the whole horizon") && whole.contains("simulated to the end"),
            "{whole}"
        );
        let receding = settings_line(&ours(cfg(false)));
        assert!(receding.contains("executed per plan") && !receding.contains("whole horizon"), "{receding}");
    }

    #[test]
    fn the_table_puts_ours_beside_the_papers_numbers_and_refuses_duplicates() {
        let dir = std::env::temp_dir().join(format!("dexdeform-table-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        eval_file(&dir.join("a/eval"), "folding", "dexdeform", &[0.5, 0.7]);
        eval_file(&dir.join("b"), "folding", "trajopt", &[0.1, 0.1]);
        let r = collect(std::slice::from_ref(&dir)).unwrap();
        assert_eq!(r.len(), 2);
        let md = write(&r, &dir.join("out")).unwrap();
        let row = md.lines().find(|l| l.starts_with("| DexDeform |")).unwrap();
        assert!(row.contains("**0.600 ± 0.100**") && row.contains("0.970 ± 0.021"), "{row}");
        let row = md.lines().find(|l| l.starts_with("| PPO |")).unwrap();
        assert!(row.contains("– / 0.361 ± 0.173"), "{row}");
        assert!(!md.contains("| rope |"), "only tasks with results are columns");
        let j: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("out/table1.json")).unwrap()).unwrap();
        assert_eq!(j["tasks"]["folding"]["dexdeform"]["paper"]["mean"], 0.970);
        assert_eq!(j["tasks"]["folding"]["dexdeform"]["ours"]["per_goal"][1], 0.7);
        let png = std::fs::read(dir.join("out/table1_folding.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        eval_file(&dir.join("c"), "folding", "trajopt", &[0.2]);
        let e = collect(std::slice::from_ref(&dir)).unwrap_err().to_string();
        assert!(e.contains("two results for trajopt on folding"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_papers_numbers_are_table_1() {
        assert_eq!(paper("dexdeform", "wrap"), Some((0.845, 0.050)));
        assert_eq!(paper("skill-only", "flip"), None);
        assert_eq!(paper("bc", "rope"), Some((0.557, 0.377)));
        assert_eq!(paper("nn-trajopt", "folding"), None);
    }
}
