//! `dexdeform retarget FRAMES.jsonl --task T -o actions.npz`: human hand keypoints → an action
//! trajectory for the task's hands that replays in the simulator.
//!
//! Input: JSON lines, one frame per line (blank lines skipped):
//! `{"right": [[x, y, z], … 21 points], "left": [[x, y, z], …]}` — the hands the task uses must be
//! present; points in metres, MediaPipe / Leap order (0 wrist; thumb 1–4; index 5–8; middle 9–12;
//! ring 13–16; little 17–20), axes as the simulator's (y up). Other fields (e.g. `"t"`) are ignored.
//!
//! Output (`.npz` via `core::io::npz`, numpy loads it): `actions` (frames × action_dim, f32), `qpos_targets`
//! (frames × hands × 24) and `base_targets` (frames × hands × 7: position, quaternion x y z w).
//! A path ending in `.npy` gets `actions` alone.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use dexdeform_core::hand::retarget::{retarget_frames, Anchor, FrameKeypoints, RetargetParams};
use dexdeform_core::hand::{HandError, HandTask};
use dexdeform_core::io::{npy, npz::NpzWriter};
use serde_json::Value;

use super::task::TaskArgs;

/// Arguments of `dexdeform retarget`.
#[derive(clap::Args)]
pub struct Args {
    /// Keypoint frames, JSON lines.
    pub frames: PathBuf,
    #[command(flatten)]
    pub task: TaskArgs,
    /// Output `.npz` (or `.npy` for the actions alone).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Keypoints are absolute (world position ÷ task scale) instead of relative to the first frame.
    #[arg(long)]
    pub absolute: bool,
    /// Cap |base action| per component per step, a finite number ≥ 0 (default: unclamped, like the
    /// original's control).
    #[arg(long, value_parser = super::args::non_negative_f32)]
    pub max_base_action: Option<f32>,
}

fn points(v: &Value, path: &Path, line: usize, hand: &str) -> Result<Vec<[f32; 3]>> {
    let arr = v.as_array().with_context(|| {
        format!("{}:{line}: field {hand:?} must be an array of [x, y, z] keypoints", path.display())
    })?;
    arr.iter()
        .enumerate()
        .map(|(i, p)| {
            let xyz = p.as_array().filter(|a| a.len() == 3).with_context(|| {
                format!("{}:{line}: {hand}[{i}] must be [x, y, z], found {p}", path.display())
            })?;
            let mut out = [0.0f32; 3];
            for (c, x) in xyz.iter().enumerate() {
                // JSON has no NaN; null is how most writers encode it
                out[c] = match x {
                    Value::Null => f32::NAN,
                    _ => x.as_f64().with_context(|| {
                        format!("{}:{line}: {hand}[{i}][{c}] is not a number: {x}", path.display())
                    })? as f32,
                };
            }
            Ok(out)
        })
        .collect()
}

/// Read a JSON-lines keypoint file: the frames and the 1-based line each came from.
pub fn read_frames(path: &Path) -> Result<(Vec<FrameKeypoints>, Vec<usize>)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut frames = Vec::new();
    let mut lines = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: Value = serde_json::from_str(line)
            .with_context(|| format!("{}:{}: not valid JSON", path.display(), i + 1))?;
        if !v.is_object() {
            bail!(
                "{}:{}: each line must be a JSON object with \"right\" and/or \"left\"",
                path.display(),
                i + 1
            );
        }
        let get = |k: &str| -> Result<Option<Vec<[f32; 3]>>> {
            match v.get(k) {
                None | Some(Value::Null) => Ok(None),
                Some(h) => points(h, path, i + 1, k).map(Some),
            }
        };
        frames.push(FrameKeypoints { right: get("right")?, left: get("left")? });
        lines.push(i + 1);
    }
    if frames.is_empty() {
        bail!("{}: no frames", path.display());
    }
    Ok((frames, lines))
}

/// Run `dexdeform retarget`.
pub fn run(a: Args) -> Result<()> {
    let task = HandTask::by_name(a.task.kind().name())?;
    let (frames, lines) = read_frames(&a.frames)?;
    let params = RetargetParams {
        anchor: if a.absolute { Anchor::Absolute } else { Anchor::Relative },
        max_base_action: a.max_base_action,
        ..RetargetParams::default()
    };
    let r = retarget_frames(task, &frames, &params).map_err(|e| {
        let at = match &e {
            HandError::Keypoints { frame, .. } => format!("{}:{}", a.frames.display(), lines[*frame]),
            _ => a.frames.display().to_string(),
        };
        anyhow::Error::new(e).context(format!("retargeting {at} for task {}", task.name))
    })?;
    let n = frames.len();
    let hands = task.hands.len();
    let dim = r.actions.len() / n;
    let qpos: Vec<f32> = r.targets.iter().flatten().flatten().copied().collect();
    let base: Vec<f32> = r
        .base_targets
        .iter()
        .flatten()
        .flat_map(|p| {
            let q = p.rotation;
            [p.position.x, p.position.y, p.position.z, q.x, q.y, q.z, q.w]
        })
        .collect();
    let bytes = if a.output.extension().is_some_and(|e| e == "npy") {
        npy::write(&npy::Array::from_f32(&[n, dim], &r.actions))
    } else {
        NpzWriter::new()
            .f32("actions", &[n, dim], &r.actions)
            .f32("qpos_targets", &[n, hands, 24], &qpos)
            .f32("base_targets", &[n, hands, 7], &base)
            .finish()
    };
    crate::util::write_atomic(&a.output, &bytes)?;
    println!("wrote {n} actions of {dim} values for task {} to {}", task.name, a.output.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Keypoints made by `dexdeform hand pose --json` (÷ task scale) for a hand closing its fingers
    /// over 30 frames, and the joint angles that made them.
    const FRAMES: &str = include_str!("../../../core/src/hand/testdata/folding_close.jsonl");
    const QPOS: &str = include_str!("../../../core/src/hand/testdata/folding_close_qpos.json");

    fn temp(name: &str, text: &str) -> PathBuf {
        let p = std::env::temp_dir().join(format!("dexdeform-retarget-{}-{name}", std::process::id()));
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn fixture_frames_retarget_to_the_angles_that_made_them() {
        let (frames, lines) = read_frames(&temp("ok.jsonl", FRAMES)).unwrap();
        assert_eq!((frames.len(), lines[29]), (30, 30));
        let truth: Vec<Vec<f32>> = serde_json::from_str(QPOS).unwrap();
        let params = RetargetParams { anchor: Anchor::Absolute, ..Default::default() };
        let r = retarget_frames(HandTask::by_name("folding").unwrap(), &frames, &params).unwrap();
        for (k, (t, q)) in r.targets.iter().zip(&truth).enumerate() {
            let worst = t[0].iter().zip(q).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(worst < 1e-4, "frame {k}: {worst} rad");
        }
    }

    #[test]
    fn retargeted_actions_replay_in_the_simulator() {
        use dexdeform_core::hand::coupling;
        use dexdeform_core::hand::{CapsuleConvention, Rig};
        use dexdeform_core::mpm::{Material, Params, Simulator, State};
        use dexdeform_core::sampling::Solid;
        let (frames, _) = read_frames(&temp("replay.jsonl", FRAMES)).unwrap();
        let task = HandTask::by_name("folding").unwrap();
        let r = retarget_frames(task, &frames[..10], &RetargetParams::default()).unwrap();
        let rig = Rig::for_task(task, CapsuleConvention::Original);
        // the Folding wrapper, sparsely sampled
        let solid = Solid::Cylinder { center: [0.5, 0.061875, 0.6], radius: 0.16, half_height: 0.01 };
        let x: Vec<[f32; 3]> = solid
            .sample(300, &mut dexdeform_core::rng::Pcg32::new(1, 0))
            .iter()
            .map(|p| p.to_array())
            .collect();
        let mut sim = Simulator::<32>::new(
            Params::default(),
            vec![Material::default()],
            coupling::mpm_colliders(&rig, task.hand_friction),
            vec![0; x.len()],
        )
        .unwrap();
        let ep =
            coupling::run(&rig, &mut sim, &Rig::initial_states(task), State::at_rest(x), &r.actions).unwrap();
        assert_eq!(ep.episode.steps(), 10);
        // the fingers closed as the keypoints did
        let (q0, q1) = (&ep.rollout.states[0][0].qpos, &ep.rollout.states[10][0].qpos);
        assert!(q1[3] > q0[3] + 0.1, "FFJ2 {} → {}", q0[3], q1[3]);
    }

    #[test]
    fn json_problems_name_the_line_and_field() {
        let e = read_frames(&temp("a.jsonl", "\n{\"right\": [[0, 0]]}\n")).unwrap_err().to_string();
        assert!(e.ends_with(":2: right[0] must be [x, y, z], found [0,0]"), "{e}");
        let e = read_frames(&temp("b.jsonl", "[1, 2]\n")).unwrap_err().to_string();
        assert!(e.ends_with(":1: each line must be a JSON object with \"right\" and/or \"left\""), "{e}");
        let e = read_frames(&temp("c.jsonl", "{\"left\": [[0, \"a\", 0]]}\n")).unwrap_err().to_string();
        assert!(e.ends_with(":1: left[0][1] is not a number: \"a\""), "{e}");
        // null coordinates become NaN and are reported by the retargeter
        let (f, _) = read_frames(&temp("d.jsonl", "{\"right\": [[0, null, 0]]}\n")).unwrap();
        assert!(f[0].right.as_ref().unwrap()[0][1].is_nan());
    }

    #[test]
    fn cli_writes_an_npz_numpy_can_read() {
        let out = std::env::temp_dir().join(format!("dexdeform-retarget-{}-out.npz", std::process::id()));
        run(Args {
            frames: temp("cli.jsonl", FRAMES),
            task: dexdeform_core::task::TaskKind::Folding.into(),
            output: out.clone(),
            absolute: true,
            max_base_action: None,
        })
        .unwrap();
        let z = dexdeform_core::io::npz::Npz::read(&std::fs::read(&out).unwrap()).unwrap();
        let (a, shape) = z.f32("actions", &[Some(30), Some(26)]).unwrap();
        assert_eq!(shape, [30, 26]);
        assert!(a.iter().all(|v| v.is_finite()));
        let (q, _) = z.f32("qpos_targets", &[Some(30), Some(1), Some(24)]).unwrap();
        let truth: Vec<Vec<f32>> = serde_json::from_str(QPOS).unwrap();
        assert!((q[29 * 24 + 3] - truth[29][3]).abs() < 1e-4);
        z.f32("base_targets", &[Some(30), Some(1), Some(7)]).unwrap();
    }
}
