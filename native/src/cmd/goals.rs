//! `dexdeform goals`: evaluation goal configurations of a task — final shapes of held-out scripted
//! demonstrations (indices from 1000 on, never used for training), optionally augmented by a
//! translation in the xz plane and a rotation about y, as the paper's exploration does. Each goal is
//! a `.ply` plus an entry in `goals.json` saying how it was made.

use std::path::PathBuf;

use anyhow::{Context, Result};
use dexdeform_core::io::ply;
use dexdeform_core::rng::Pcg32;
use dexdeform_core::task::demo::{self, Script};
use dexdeform_core::task::{Env, EnvParams};
use glam::{Quat, Vec3};

use super::task::TaskVariantArgs;

/// Demonstration indices from this one on are never used for training: evaluation goals come from
/// them.
pub const FIRST_HELD_OUT: u64 = 1000;

/// Arguments of `dexdeform goals`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub task: TaskVariantArgs,
    /// Number of goals (1 to 10000).
    #[arg(long, default_value_t = 5, value_parser = super::args::u64_in::<1, 10_000>)]
    pub count: u64,
    /// First held-out demonstration index (at least 1000: lower indices are training demonstrations;
    /// --first + --count must not overflow).
    #[arg(long, default_value_t = FIRST_HELD_OUT, value_parser = super::args::u64_in::<FIRST_HELD_OUT, { u64::MAX - 10_000 }>)]
    pub first: u64,
    /// Largest augmentation translation in x and z (simulation units, 0 to 1); 0 = none.
    #[arg(long, default_value_t = 0.0, value_parser = super::args::unit_length)]
    pub translate: f32,
    /// Largest augmentation rotation about y (radians, 0 to 2π); 0 = none.
    #[arg(long, default_value_t = 0.0, value_parser = super::args::angle)]
    pub rotate: f32,
    /// Particles per object (default: the task's; 1 to 10^7).
    #[arg(long, value_parser = super::args::particles)]
    pub particles: Option<usize>,
    /// Output folder.
    #[arg(short, long)]
    pub output: PathBuf,
}

/// One goal's record in `goals.json`.
#[derive(serde::Serialize, serde::Deserialize, Clone, Debug)]
pub struct Goal {
    /// The goal cloud.
    pub file: PathBuf,
    /// Task and variant.
    pub task: String,
    /// Variant.
    pub variant: String,
    /// Held-out demonstration index whose final shape it is.
    pub demonstration: u64,
    /// Augmentation translation (x, z).
    pub translation: [f32; 2],
    /// Augmentation rotation about y through the centroid (radians).
    pub rotation: f32,
}

/// Rotate `points` about the vertical axis through their centroid by `angle`, then shift by (tx, tz).
pub fn augment(points: &[[f32; 3]], tx: f32, tz: f32, angle: f32) -> Vec<[f32; 3]> {
    let c = points.iter().map(|p| Vec3::from(*p)).sum::<Vec3>() / points.len().max(1) as f32;
    let q = Quat::from_rotation_y(angle);
    points
        .iter()
        .map(|p| {
            let v = q * (Vec3::from(*p) - Vec3::new(c.x, 0.0, c.z)) + Vec3::new(c.x + tx, 0.0, c.z + tz);
            v.to_array()
        })
        .collect()
}

/// Make the goals; returns their records.
pub fn make(a: &Args) -> Result<Vec<Goal>> {
    let kind = a.task.kind();
    let variant = a.task.variant_or_first()?;
    anyhow::ensure!(
        a.first >= FIRST_HELD_OUT && a.first.checked_add(a.count).is_some(),
        "--first {}: held-out demonstrations start at index {FIRST_HELD_OUT} (lower ones are training \
         indices) and --first + --count must not overflow",
        a.first
    );
    anyhow::ensure!(a.count > 0 && a.count <= 10_000, "--count {}: expected 1 to 10000 goals", a.count);
    for (name, v) in [("--translate", a.translate), ("--rotate", a.rotate)] {
        anyhow::ensure!(v.is_finite() && v >= 0.0, "{name} {v}: expected a finite value ≥ 0");
    }
    crate::util::ensure_writable_dir(&a.output)?;
    let mut env =
        Env::<64>::new(kind, EnvParams { particles_per_object: a.particles, ..Default::default() })?;
    let mut rng = Pcg32::new(a.first, 0x90a1);
    let pb = crate::util::progress(a.count, "goals");
    let mut out = Vec::new();
    for k in 0..a.count {
        let index = a.first + k;
        env.reset(index)?;
        let script = Script::new(kind, variant, env.hands(), index).with_context(|| {
            format!("no scripted demonstrator for {} / {variant} to make goals from", kind.name())
        })?;
        demo::run(&mut env, &script, |_, _| {}).with_context(|| format!("held-out demonstration {index}"))?;
        let (tx, tz) = (rng.range_f32(-a.translate, a.translate), rng.range_f32(-a.translate, a.translate));
        let angle = rng.range_f32(-a.rotate, a.rotate);
        let points = augment(env.particles(), tx, tz, angle);
        let file = a.output.join(format!("{}_{variant}_goal_{k:02}.ply", kind.name()));
        let labels = env.objects().to_vec();
        crate::util::write_atomic(&file, &ply::write(&ply::PointCloud { points, labels }))?;
        out.push(Goal {
            file,
            task: kind.name().to_string(),
            variant: variant.to_string(),
            demonstration: index,
            translation: [tx, tz],
            rotation: angle,
        });
        pb.inc(1);
    }
    pb.finish_and_clear();
    let path = a.output.join("goals.json");
    crate::util::write_atomic(&path, &serde_json::to_vec_pretty(&out)?)?;
    Ok(out)
}

/// Run `dexdeform goals`.
pub fn run(a: Args) -> Result<()> {
    let g = make(&a)?;
    println!("wrote {} goals and {}", g.len(), a.output.join("goals.json").display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn augmentation_is_a_rigid_motion_about_the_centroid() {
        let pts = [[0.4, 0.1, 0.5], [0.6, 0.1, 0.5], [0.5, 0.2, 0.7]];
        let out = augment(&pts, 0.05, -0.02, core::f32::consts::FRAC_PI_2);
        let d = |a: [f32; 3], b: [f32; 3]| (Vec3::from(a) - Vec3::from(b)).length();
        for i in 0..3 {
            assert!((out[i][1] - pts[i][1]).abs() < 1e-6, "heights kept");
            for j in 0..3 {
                assert!((d(out[i], out[j]) - d(pts[i], pts[j])).abs() < 1e-5, "distances kept");
            }
        }
        let c0 = pts.iter().map(|p| Vec3::from(*p)).sum::<Vec3>() / 3.0;
        let c1 = out.iter().map(|p| Vec3::from(*p)).sum::<Vec3>() / 3.0;
        assert!((c1 - c0 - Vec3::new(0.05, 0.0, -0.02)).length() < 1e-5, "centroid moves by the translation");
    }
}
