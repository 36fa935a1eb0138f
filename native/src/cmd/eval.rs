//! `dexdeform eval`: a method on a task's evaluation goals, scored as the paper does — normalized
//! improvement of the Sinkhorn distance, mean ± std over the goals — written as JSON and as a
//! markdown table.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};

use super::{goals, trajopt};

/// Arguments of `dexdeform eval`.
#[derive(clap::Args)]
pub struct Args {
    /// Method: `trajopt` (the baseline from zero actions).
    #[arg(long, default_value = "trajopt")]
    pub method: String,
    /// Task.
    #[arg(long)]
    pub task: String,
    /// Folder of goals made by `dexdeform goals` (made there with defaults when it has none).
    #[arg(long)]
    pub goals: PathBuf,
    /// Adam iterations per goal.
    #[arg(long, default_value_t = 10)]
    pub iterations: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 0.1)]
    pub lr: f32,
    /// Particles per object (default: the task's).
    #[arg(long)]
    pub particles: Option<usize>,
    /// Environment steps optimised from zero actions (default: the task's horizon).
    #[arg(long)]
    pub steps: Option<usize>,
    /// TrajOpt's loss on the final particles: `sinkhorn` or `shape` (see `dexdeform trajopt`).
    #[arg(long, default_value = "sinkhorn")]
    pub loss: String,
    /// Weight of TrajOpt's fingertip contact term (0 = the shape loss alone).
    #[arg(long, default_value_t = 1.0)]
    pub contact: f64,
    /// Output folder.
    #[arg(short, long)]
    pub output: PathBuf,
}

/// Run `dexdeform eval`.
pub fn run(a: Args) -> Result<()> {
    if a.method != "trajopt" {
        bail!("method {:?} is not available (available: trajopt)", a.method);
    }
    let index = a.goals.join("goals.json");
    let list: Vec<goals::Goal> = if index.exists() {
        let bytes = std::fs::read(&index).with_context(|| format!("reading {}", index.display()))?;
        serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", index.display()))?
    } else {
        goals::make(&goals::Args {
            task: a.task.clone(),
            variant: None,
            count: 5,
            first: 1000,
            translate: 0.0,
            rotate: 0.0,
            particles: a.particles,
            output: a.goals.clone(),
        })?
    };
    std::fs::create_dir_all(&a.output).with_context(|| format!("creating {}", a.output.display()))?;
    let mut rows = Vec::new();
    // Each goal's outcome is kept beside its trajectory with the settings that made it: a rerun with
    // the same settings resumes after the last finished goal.
    let settings = serde_json::json!({
        "method": a.method, "task": a.task, "iterations": a.iterations, "lr": a.lr, "steps": a.steps,
        "contact": a.contact, "loss": a.loss, "particles": a.particles,
    });
    for (k, g) in list.iter().enumerate() {
        let done = a.output.join(format!("{}_{}_{k:02}_outcome.json", a.method, a.task));
        let previous: Option<trajopt::Outcome> = std::fs::read(&done)
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .filter(|v| v["settings"] == settings && v["goal"] == serde_json::json!(g.file))
            .and_then(|v| serde_json::from_value(v["outcome"].clone()).ok());
        let o = match previous {
            Some(o) => {
                println!("goal {k}: already done ({})", done.display());
                o
            }
            None => {
                let o = trajopt::optimise(&trajopt::Args {
                    task: a.task.clone(),
                    goal: g.file.clone(),
                    init: None,
                    steps: a.steps,
                    iterations: a.iterations,
                    lr: a.lr,
                    contact: a.contact,
                    loss: a.loss.clone(),
                    particles: a.particles,
                    seed: Some(0),
                    output: a.output.join(format!("{}_{}_{k:02}.npz", a.method, a.task)),
                })?;
                let rec = serde_json::json!({ "settings": settings, "goal": g.file, "outcome": o });
                crate::util::write_atomic(&done, &serde_json::to_vec_pretty(&rec)?)?;
                o
            }
        };
        println!("goal {k}: normalized improvement {:.3}", o.normalized_improvement);
        rows.push((g.file.clone(), o));
    }
    let v: Vec<f64> = rows.iter().map(|r| r.1.normalized_improvement).collect();
    let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
    let std = (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let json = serde_json::json!({
        "settings": settings,
        "normalized_improvement": { "mean": mean, "std": std, "per_goal": v },
        "goals": rows.iter().map(|r| &r.0).collect::<Vec<_>>(),
        "runs": rows.iter().map(|r| &r.1).collect::<Vec<_>>(),
    });
    let jp = a.output.join(format!("eval_{}_{}.json", a.method, a.task));
    crate::util::write_atomic(&jp, &serde_json::to_vec_pretty(&json)?)?;
    let md = format!(
        "| method | {task} |\n|---|---|\n| {m} | {mean:.3} ± {std:.3} |\n\n{n} goals; {it} Adam iterations \
         each, lr {lr}, loss {loss}, contact weight {c}, {steps} steps, {parts} particles per object.\n",
        task = a.task,
        m = a.method,
        n = v.len(),
        it = a.iterations,
        lr = a.lr,
        loss = a.loss,
        c = a.contact,
        steps = a.steps.map_or("the horizon's".to_string(), |s| s.to_string()),
        parts = a.particles.map_or("the task's".to_string(), |s| s.to_string()),
    );
    let mp = a.output.join(format!("eval_{}_{}.md", a.method, a.task));
    crate::util::write_atomic(&mp, md.as_bytes())?;
    println!("{md}wrote {} and {}", jp.display(), mp.display());
    Ok(())
}
