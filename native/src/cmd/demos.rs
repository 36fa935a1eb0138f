//! `dexdeform demos`: scripted demonstrations of a task's variants, as trajectory files with
//! renders and the score against the shape each demonstration intends.

use std::path::PathBuf;

use anyhow::{Context, Result};
use dexdeform_core::io::trajectory::{Recorder, Source};
use dexdeform_core::metric::sinkhorn::{self, SinkhornParams};
use dexdeform_core::metric::NormalizedImprovement;
use dexdeform_core::task::demo::{self, Script};
use dexdeform_core::task::{Env, EnvParams};

use super::task::TaskVariantArgs;
use super::traj;

/// Arguments of `dexdeform demos`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub task: TaskVariantArgs,
    /// Demonstrations per variant (1 to 100000).
    #[arg(long, default_value_t = 10, value_parser = super::args::u64_in::<1, 100_000>)]
    pub count: u64,
    /// First demonstration index (seeds the demonstrator's random parameters and the particles;
    /// --first + --count must not overflow).
    #[arg(long, default_value_t = 0, value_parser = super::args::u64_in::<0, { u64::MAX - 100_000 }>)]
    pub first: u64,
    /// Particles per object (default: the task's counts; 1 to 10^7).
    #[arg(long, value_parser = super::args::particles)]
    pub particles: Option<usize>,
    /// Environment steps between stored particle frames (1 to 10^6).
    #[arg(long, default_value_t = 5, value_parser = super::args::steps)]
    pub stride: usize,
    /// Render a GIF and key frames of each demonstration.
    #[arg(long)]
    pub render: bool,
    /// Points per cloud for the score (seeded subsample; 0 = all particles; at most 10^7).
    #[arg(long, default_value_t = 3000, value_parser = super::args::points_or_all)]
    pub score_points: usize,
    /// Output folder.
    #[arg(short, long)]
    pub output: PathBuf,
}

/// One demonstration's summary, as written to `summary.json`.
#[derive(serde::Serialize)]
pub struct DemoSummary {
    /// Trajectory file.
    pub file: PathBuf,
    /// Variant.
    pub variant: String,
    /// Index.
    pub index: u64,
    /// Sinkhorn distance of the initial shape to the intended one.
    pub d0: f64,
    /// Sinkhorn distance of the final shape to the intended one.
    pub d_final: f64,
    /// Normalized improvement (d0 − dT)/d0, clamped at 0.
    pub normalized_improvement: f64,
    /// Render, if made.
    pub gif: Option<PathBuf>,
}

/// Make the demonstrations; returns their summaries.
pub fn make(a: &Args) -> Result<Vec<DemoSummary>> {
    let kind = a.task.kind();
    let variants: Vec<String> = match a.task.variant()? {
        Some(v) => vec![v.to_string()],
        None => kind.variants().iter().map(|s| s.to_string()).collect(),
    };
    let end = a.first.checked_add(a.count).with_context(|| {
        format!("--first {} + --count {} overflows the demonstration index", a.first, a.count)
    })?;
    crate::util::ensure_writable_dir(&a.output)?;
    let params = EnvParams { particles_per_object: a.particles, ..EnvParams::default() };
    let mut env = Env::<64>::new(kind, params)?;
    let total = variants.len() as u64 * a.count;
    let pb = crate::util::progress(total * kind.spec().horizon as u64, "demos");
    let mut out = Vec::new();
    for variant in &variants {
        for index in a.first..end {
            env.reset(index)?;
            let script = Script::new(kind, variant, env.hands(), index)
                .with_context(|| format!("no scripted demonstrator for {} / {variant} yet", kind.name()))?;
            let goal = demo::goal(kind, variant, env.particles())
                .with_context(|| format!("no intended shape for {} / {variant}", kind.name()))?;
            let mut rec =
                Recorder::new(&env, variant, index, Source::Scripted, script.parameters.clone(), a.stride);
            demo::run(&mut env, &script, |e, act| {
                rec.record(e, act);
                pb.inc(1);
            })
            .with_context(|| format!("{} / {variant} demonstration {index}", kind.name()))?;
            let t = rec.finish(&env);
            let file = a.output.join(format!("{}_{variant}_{index:02}.npz", kind.name()));
            traj::write(&file, &t)?;
            let sp = SinkhornParams::default();
            let d0 = sinkhorn::score_against(&t.frames[0], &goal, a.score_points, &sp)?;
            let d_final = sinkhorn::score_against(&t.final_state.x, &goal, a.score_points, &sp)?;
            let ni = NormalizedImprovement::new(d0, d_final).value();
            let gif = if a.render {
                Some(traj::save_renders(
                    &t,
                    &file.with_extension(""),
                    320,
                    240,
                    6,
                    true,
                    &traj::camera_for(&t.meta.task),
                )?)
            } else {
                None
            };
            let line =
                format!("{}: d0 {d0:.4}  dT {d_final:.4}  normalized improvement {ni:.3}", file.display());
            // A hidden bar (stderr not a terminal: logs, CI) drops `println`; the line still goes out.
            if pb.is_hidden() {
                println!("{line}");
            } else {
                pb.println(line);
            }
            out.push(DemoSummary {
                file,
                variant: variant.clone(),
                index,
                d0,
                d_final,
                normalized_improvement: ni,
                gif,
            });
        }
    }
    pb.finish_and_clear();
    Ok(out)
}

/// Run `dexdeform demos`.
pub fn run(a: Args) -> Result<()> {
    let s = make(&a)?;
    let path = a.output.join("summary.json");
    crate::util::write_atomic(&path, &serde_json::to_vec_pretty(&s)?)?;
    println!("wrote {} demonstrations and {}", s.len(), path.display());
    Ok(())
}
