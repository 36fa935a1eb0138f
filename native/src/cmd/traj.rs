//! Shared plumbing of the trajectory commands: reading and writing trajectory files (with their
//! JSON sidecar), rendering them, and the environment a trajectory came from.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use dexdeform_core::geom::Pose;
use dexdeform_core::hand::{CapsuleConvention, HandTask, Rig};
use dexdeform_core::io::trajectory::Trajectory;
use dexdeform_core::render::{self, Camera, Image, Scene};
use glam::{Quat, Vec3};

use crate::util::write_atomic;

/// Read and validate a trajectory `.npz`.
pub fn read(path: &Path) -> Result<Trajectory> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Trajectory::from_npz(&bytes).with_context(|| format!("reading trajectory {}", path.display()))
}

/// Write a trajectory as `.npz` plus its metadata as `.json` beside it (both atomically).
pub fn write(path: &Path, t: &Trajectory) -> Result<()> {
    write_atomic(path, &t.to_npz())?;
    let meta = serde_json::to_vec_pretty(&t.meta)?;
    write_atomic(&path.with_extension("json"), &meta)?;
    Ok(())
}

/// The camera of the renders: beside the table, looking at the dough from +x and above.
pub fn side_camera() -> Camera {
    Camera { eye: Vec3::new(1.2, 0.55, 0.2), target: Vec3::new(0.5, 0.08, 0.58), fov_y: 0.75 }
}

/// The camera of a task's renders: [`side_camera`], raised for Flip, whose wrapper is tossed above the
/// hand at y 0.3–0.6 (the table camera's view ends near y 0.45 there), and for Wrap from beyond the
/// rope's far side, so the rope runs across the picture and the hand does not hide the ball, and for
/// Bun from above the front, between the two hands that hold the dough from the ±x sides.
pub fn camera_for(task: &str) -> Camera {
    match task {
        "bun" => Camera { eye: Vec3::new(0.5, 0.85, 0.25), target: Vec3::new(0.5, 0.08, 0.6), fov_y: 0.5 },
        "flip" => Camera { eye: Vec3::new(1.25, 0.8, 0.25), target: Vec3::new(0.5, 0.38, 0.55), fov_y: 0.75 },
        "wrap" => Camera { eye: Vec3::new(0.85, 0.6, 1.25), target: Vec3::new(0.5, 0.1, 0.5), fov_y: 0.75 },
        _ => side_camera(),
    }
}

/// Render every frame of a trajectory (particles and, with `hands`, the hand colliders at that step).
pub fn render_frames(
    t: &Trajectory,
    camera: &Camera,
    width: usize,
    height: usize,
    hands: bool,
) -> Result<Vec<Image>> {
    let task = HandTask::by_name(&t.meta.task).with_context(|| format!("task {:?}", t.meta.task))?;
    let shapes = Rig::for_task(task, CapsuleConvention::Original).shapes();
    let frames = t
        .frames
        .iter()
        .zip(&t.frame_steps)
        .map(|(f, &step)| {
            let points: Vec<Vec3> = f.iter().map(|p| Vec3::from(*p)).collect();
            let colliders: Vec<_> = shapes
                .iter()
                .take(if hands { shapes.len() } else { 0 })
                .zip(&t.collider_poses[step])
                .map(|(s, p)| {
                    (*s, Pose::new(Vec3::new(p[0], p[1], p[2]), Quat::from_xyzw(p[3], p[4], p[5], p[6])))
                })
                .collect();
            let scene =
                Scene { points: &points, objects: &t.objects, point_radius: 0.0045, colliders: &colliders };
            render::render(&scene, camera, width, height)
        })
        .collect();
    Ok(frames)
}

/// Write `stem.gif` (all frames) and a strip of `stem_XX.png` key frames from `camera`, with or
/// without the `hands`; returns the GIF's path.
pub fn save_renders(
    t: &Trajectory,
    stem: &Path,
    width: usize,
    height: usize,
    key_frames: usize,
    hands: bool,
    camera: &Camera,
) -> Result<PathBuf> {
    let frames = render_frames(t, camera, width, height, hands)?;
    let gif = stem.with_extension("gif");
    crate::picture::save_gif(&frames, 8, &gif)?;
    if key_frames > 0 && !frames.is_empty() {
        for k in 0..key_frames {
            let i = (k * (frames.len() - 1)) / (key_frames - 1).max(1);
            let name = format!("{}_{k:02}.png", stem.file_name().unwrap_or_default().to_string_lossy());
            crate::picture::save_png(&frames[i], &stem.with_file_name(name))?;
        }
    }
    Ok(gif)
}
