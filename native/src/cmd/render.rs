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
    /// Image width in pixels.
    #[arg(long, default_value_t = 480)]
    pub width: usize,
    /// Image height in pixels.
    #[arg(long, default_value_t = 360)]
    pub height: usize,
}

/// Render the input to the output picture.
pub fn run(a: Args) -> Result<()> {
    if a.input.extension().is_some_and(|e| e == "npz") {
        let t = super::traj::read(&a.input)?;
        let gif = super::traj::save_renders(&t, &a.output.with_extension(""), a.width, a.height, 6)?;
        println!("wrote {} ({} frames) and 6 key frames", gif.display(), t.frames.len());
        return Ok(());
    }
    let bytes = std::fs::read(&a.input).with_context(|| format!("reading {}", a.input.display()))?;
    let cloud = ply::read(&bytes).with_context(|| format!("reading {}", a.input.display()))?;
    let points: Vec<Vec3> = cloud.points.iter().map(|p| Vec3::from(*p)).collect();
    let scene = Scene { points: &points, objects: &cloud.labels, point_radius: 0.004, colliders: &[] };
    let img = render::render(&scene, &Camera::default(), a.width, a.height);
    crate::picture::save_png(&img, &a.output)?;
    println!("wrote {}", a.output.display());
    Ok(())
}
