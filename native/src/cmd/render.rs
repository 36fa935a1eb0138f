//! `dexdeform render`: pictures of point clouds and trajectories from the fixed camera, with the
//! software renderer of the core (no GPU needed).

use std::path::PathBuf;

use anyhow::{Context, Result};
use dexdeform_core::io::ply;
use dexdeform_core::render::{self, Camera, Scene};
use glam::Vec3;

/// Arguments of `dexdeform render`.
#[derive(clap::Args)]
pub struct Args {
    /// Input: a `.ply` point cloud or a trajectory `.npz`.
    pub input: PathBuf,
    /// Output: `.png` for a cloud; `.gif` for a trajectory (with `_XX.png` key frames beside it).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Image width in pixels (1 to 8192).
    #[arg(long, default_value_t = 480, value_parser = super::args::usize_in::<1, { super::args::MAX_PIXELS }>)]
    pub width: usize,
    /// Image height in pixels (1 to 8192).
    #[arg(long, default_value_t = 360, value_parser = super::args::usize_in::<1, { super::args::MAX_PIXELS }>)]
    pub height: usize,
    /// Leave the hands out of a trajectory's pictures, to see the dough they hold.
    #[arg(long)]
    pub dough_only: bool,
    /// Camera position `x,y,z` (sim units, finite; default: the task's camera, or the table camera
    /// for a cloud).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, value_parser = super::args::finite_f32)]
    pub eye: Option<Vec<f32>>,
    /// Point the camera looks at, `x,y,z` (finite; default: that of the camera `--eye` replaces).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, value_parser = super::args::finite_f32)]
    pub target: Option<Vec<f32>>,
}

/// `base` with the `--eye` and `--target` of `a` put in.
fn camera(a: &Args, base: Camera) -> Result<Camera> {
    let v = |c: &Option<Vec<f32>>, d: Vec3, name: &str| match c.as_deref() {
        None => Ok(d),
        Some(&[x, y, z]) => Ok(Vec3::new(x, y, z)),
        Some(c) => anyhow::bail!("--{name} takes three numbers x,y,z, got {}", c.len()),
    };
    Ok(Camera { eye: v(&a.eye, base.eye, "eye")?, target: v(&a.target, base.target, "target")?, ..base })
}

/// Render the input to the output picture.
pub fn run(a: Args) -> Result<()> {
    if a.input.extension().is_some_and(|e| e == "npz") {
        let t = super::traj::read(&a.input)?;
        let gif = super::traj::save_renders(
            &t,
            &a.output.with_extension(""),
            a.width,
            a.height,
            6,
            !a.dough_only,
            &camera(&a, super::traj::camera_for(&t.meta.task))?,
        )?;
        println!("wrote {} ({} frames) and 6 key frames", gif.display(), t.frames.len());
        return Ok(());
    }
    let bytes = std::fs::read(&a.input).with_context(|| format!("reading {}", a.input.display()))?;
    let cloud = ply::read(&bytes).with_context(|| format!("reading {}", a.input.display()))?;
    let points: Vec<Vec3> = cloud.points.iter().map(|p| Vec3::from(*p)).collect();
    let scene = Scene { points: &points, objects: &cloud.labels, point_radius: 0.004, colliders: &[] };
    let img = render::render(&scene, &camera(&a, Camera::default())?, a.width, a.height);
    crate::picture::save_png(&img, &a.output)?;
    println!("wrote {}", a.output.display());
    Ok(())
}
