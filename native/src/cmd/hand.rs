//! `dexdeform hand pose`: every collider's type, size and world pose and every joint's angle for a
//! task's hands, so the model can be compared with other tools (MuJoCo, the original). The JSON also
//! lists the 21 keypoints (MediaPipe order, simulation units) that retargeting matches.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use dexdeform_core::geom::Shape;
use dexdeform_core::hand::model::{joint_index, RIGHT_COLLIDERS};
use dexdeform_core::hand::{CapsuleConvention, HandState, HandTask, Rig, Side, JOINT_NAMES, NUM_JOINTS};
use serde_json::{json, Value};

/// `dexdeform hand …`
#[derive(clap::Subcommand)]
pub enum Hand {
    /// Print collider poses and joint angles of a task's hands (initial pose, or `--qpos`).
    Pose(PoseArgs),
}

/// Capsule length convention on the command line.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Capsules {
    /// The original's: MJCF half-length used as the full segment length (default).
    Original,
    /// MuJoCo's.
    Mujoco,
}

impl From<Capsules> for CapsuleConvention {
    fn from(c: Capsules) -> Self {
        match c {
            Capsules::Original => CapsuleConvention::Original,
            Capsules::Mujoco => CapsuleConvention::Mujoco,
        }
    }
}

/// Arguments of `dexdeform hand pose`.
#[derive(clap::Args)]
pub struct PoseArgs {
    #[command(flatten)]
    pub task: super::task::TaskArgs,
    /// Joint angles (JSON): 24 numbers, or {"robot0:FFJ2": 0.3, …} (overrides), either for every hand,
    /// or per hand as {"right": …, "left": …}. Default: the task's initial configuration.
    #[arg(long)]
    pub qpos: Option<PathBuf>,
    /// Capsule length convention.
    #[arg(long, value_enum, default_value_t = Capsules::Original)]
    pub capsules: Capsules,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Also write this many seeded points on each hand's collider surfaces to `--output` (label =
    /// hand index in the task, 0 first; 1 to 10^7).
    #[arg(long, default_value_t = 2000, value_parser = super::args::points)]
    pub points: usize,
    /// PLY file for the surface points (none written without it).
    #[arg(short, long, alias = "ply")]
    pub output: Option<PathBuf>,
    /// Seed of the surface points.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Run `dexdeform hand …`.
pub fn run(h: Hand) -> Result<()> {
    match h {
        Hand::Pose(a) => pose(a),
    }
}

fn apply_qpos(v: &Value, q: &mut [f32; NUM_JOINTS], file: &Path, field: &str) -> Result<()> {
    match v {
        Value::Array(xs) => {
            if xs.len() != NUM_JOINTS {
                bail!("{}: {field} has {} angles, expected {NUM_JOINTS}", file.display(), xs.len());
            }
            for (j, x) in xs.iter().enumerate() {
                q[j] = x
                    .as_f64()
                    .filter(|x| x.is_finite())
                    .with_context(|| format!("{}: {field}[{j}] is not a finite number", file.display()))?
                    as f32;
            }
        }
        Value::Object(m) => {
            for (name, x) in m {
                let j = joint_index(name)
                    .with_context(|| format!("{}: {field}: no joint called {name:?}", file.display()))?;
                q[j] =
                    x.as_f64().filter(|x| x.is_finite()).with_context(|| {
                        format!("{}: {field}.{name} is not a finite number", file.display())
                    })? as f32;
            }
        }
        _ => bail!(
            "{}: {field} must be an array of {NUM_JOINTS} angles or an object of joint names",
            file.display()
        ),
    }
    Ok(())
}

fn load_qpos(file: &Path, states: &mut [HandState], sides: &[Side]) -> Result<()> {
    let text = std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {} as JSON", file.display()))?;
    let per_hand = v.as_object().is_some_and(|m| m.contains_key("right") || m.contains_key("left"));
    for (s, side) in states.iter_mut().zip(sides) {
        if per_hand {
            if let Some(h) = v.get(side.name()) {
                apply_qpos(h, &mut s.qpos, file, side.name())?;
            }
        } else {
            apply_qpos(&v, &mut s.qpos, file, "qpos")?;
        }
    }
    Ok(())
}

fn shape_json(s: &Shape) -> (&'static str, Value) {
    match *s {
        Shape::Capsule { radius, half_length } => {
            ("capsule", json!({"radius": radius, "half_length": half_length}))
        }
        Shape::Box { half_extents } => ("box", json!({"half_extents": half_extents.to_array()})),
        Shape::Sphere { radius } => ("sphere", json!({"radius": radius})),
    }
}

fn pose(a: PoseArgs) -> Result<()> {
    let task = HandTask::by_name(a.task.kind().name())?;
    let conv: CapsuleConvention = a.capsules.into();
    let rig = Rig::for_task(task, conv);
    let mut states = Rig::initial_states(task);
    let sides: Vec<Side> = task.hands.iter().map(|h| h.side).collect();
    if let Some(f) = &a.qpos {
        load_qpos(f, &mut states, &sides)?;
    }
    let poses = rig.colliders(&states);
    let shapes = rig.shapes();
    if let Some(path) = &a.output {
        let labels: Vec<u8> = (0..rig.hands.len() as u8).collect();
        let (pts, lab) =
            dexdeform_core::hand::observe::hand_points(&shapes, &poses, a.points, &labels, a.seed);
        let cloud = dexdeform_core::io::ply::PointCloud {
            points: pts.iter().map(|p| p.to_array()).collect(),
            labels: lab,
        };
        crate::util::write_atomic(path, &dexdeform_core::io::ply::write(&cloud))?;
        eprintln!("wrote {} hand surface points to {}", cloud.points.len(), path.display());
    }
    let mut hands = Vec::new();
    for (i, (h, s)) in rig.hands.iter().zip(&states).enumerate() {
        let joints: Vec<Value> = (0..NUM_JOINTS)
            .map(|j| json!({"name": JOINT_NAMES[j], "angle": s.qpos[j], "limits": h.model.joints[j].limits}))
            .collect();
        let colliders: Vec<Value> = (0..19)
            .map(|c| {
                let p = poses[i * 19 + c];
                let (kind, size) = shape_json(&shapes[i * 19 + c]);
                let r = p.rotation;
                json!({
                    "name": RIGHT_COLLIDERS[c].name,
                    "type": kind,
                    "size": size,
                    "position": p.position.to_array(),
                    "quat_wxyz": [r.w, r.x, r.y, r.z],
                })
            })
            .collect();
        let fk = dexdeform_core::hand::kinematics::forward(&h.model, &s.base, &s.qpos);
        let keypoints: Vec<[f32; 3]> =
            dexdeform_core::hand::kinematics::keypoints(&h.model, &fk).iter().map(|p| p.to_array()).collect();
        let b = s.base;
        hands.push(json!({
            "side": h.model.side.name(),
            "fixed_base": h.fixed_base,
            "base": {"position": b.position.to_array(), "quat_wxyz": [b.rotation.w, b.rotation.x, b.rotation.y, b.rotation.z]},
            "joints": joints,
            "colliders": colliders,
            "keypoints": keypoints,
        }));
    }
    let conv_name = match conv {
        CapsuleConvention::Original => "original",
        CapsuleConvention::Mujoco => "mujoco",
    };
    if a.json {
        let out = json!({
            "task": task.name,
            "scale": task.scale,
            "capsule_convention": conv_name,
            "action_dim": rig.action_dim(),
            "hands": hands,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "task {}: scale {}, {} hand(s), {}-D actions, capsules {conv_name}",
        task.name,
        task.scale,
        rig.hands.len(),
        rig.action_dim()
    );
    for (i, (h, s)) in rig.hands.iter().zip(&states).enumerate() {
        println!("\n{} hand, base at {:?}", h.model.side.name(), s.base.position.to_array());
        for j in 0..NUM_JOINTS {
            println!("  {:<14} {:>9.5} rad", JOINT_NAMES[j], s.qpos[j]);
        }
        for c in 0..19 {
            let p = poses[i * 19 + c];
            let (kind, _) = shape_json(&shapes[i * 19 + c]);
            println!(
                "  {:<22} {:<8} pos [{:>8.5} {:>8.5} {:>8.5}]  quat_wxyz [{:>7.4} {:>7.4} {:>7.4} {:>7.4}]",
                RIGHT_COLLIDERS[c].name,
                kind,
                p.position.x,
                p.position.y,
                p.position.z,
                p.rotation.w,
                p.rotation.x,
                p.rotation.y,
                p.rotation.z
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    //! Cross-check against the original: collider poses of every task's initial state as the original
    //! computes them (its MJCF parser + `hand_forward_kinematics`, transcribed in
    //! `core/src/hand/testdata/original_fk.py`).
    use super::*;
    use glam::{Mat3, Vec3};

    const FIXTURE: &str = include_str!("../../../core/src/hand/testdata/original_colliders.json");

    #[test]
    fn qpos_files_by_array_by_name_and_per_hand() {
        let dir = std::env::temp_dir();
        let write = |name: &str, text: &str| {
            let p = dir.join(format!("dexdeform-hand-{}-{name}", std::process::id()));
            std::fs::write(&p, text).unwrap();
            p
        };
        let task = HandTask::by_name("bun").unwrap();
        let sides = [Side::Left, Side::Right];
        let mut s = Rig::initial_states(task);
        load_qpos(&write("a.json", r#"{"right": {"FFJ2": 0.5}, "left": [0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]}"#), &mut s, &sides).unwrap();
        assert_eq!((s[1].qpos[3], s[1].qpos[2]), (0.5, task.hands[1].init_qpos[2]));
        assert!(s[0].qpos.iter().all(|&q| q == 0.1));
        let e = load_qpos(&write("b.json", "[1, 2]"), &mut s, &sides).unwrap_err().to_string();
        assert!(e.ends_with("qpos has 2 angles, expected 24"), "{e}");
        let e = load_qpos(&write("c.json", r#"{"FFJ9": 1}"#), &mut s, &sides).unwrap_err().to_string();
        assert!(e.ends_with("qpos: no joint called \"FFJ9\""), "{e}");
    }

    #[test]
    fn initial_colliders_match_the_original() {
        let fx: Value = serde_json::from_str(FIXTURE).unwrap();
        for task in dexdeform_core::hand::task::TASKS.iter() {
            let rig = Rig::for_task(task, CapsuleConvention::Original);
            let poses = rig.colliders(&Rig::initial_states(task));
            let shapes = rig.shapes();
            let hands = fx[task.name].as_array().unwrap();
            assert_eq!(hands.len() * 19, poses.len(), "{}", task.name);
            for (i, o) in hands.iter().flat_map(|h| h.as_array().unwrap()).enumerate() {
                let v3 = |v: &Value| {
                    Vec3::new(
                        v[0].as_f64().unwrap() as f32,
                        v[1].as_f64().unwrap() as f32,
                        v[2].as_f64().unwrap() as f32,
                    )
                };
                let pos = v3(&o["pos"]);
                let r = &o["R"];
                // rows of R → columns of a glam matrix
                let ro = Mat3::from_cols(v3(&r[0]), v3(&r[1]), v3(&r[2])).transpose();
                let ru = Mat3::from_quat(poses[i].rotation);
                assert!(pos.distance(poses[i].position) < 2e-6, "{} collider {i}: position", task.name);
                let size = &o["size"];
                let s0 = size[0].as_f64().unwrap() as f32;
                match (o["type"].as_str().unwrap(), shapes[i]) {
                    ("capsule", Shape::Capsule { radius, half_length }) => {
                        // the original's capsule runs along its local y, from −size[1]/2 to size[1]/2
                        assert!(ro.y_axis.distance(ru.z_axis) < 1e-5, "{} collider {i}: axis", task.name);
                        let s1 = size[1].as_f64().unwrap() as f32;
                        assert!((radius - s0).abs() < 1e-7 && (half_length - 0.5 * s1).abs() < 1e-7);
                    }
                    ("box", Shape::Box { half_extents }) => {
                        assert!(
                            (ro - ru).abs_diff_eq(Mat3::ZERO, 1e-5),
                            "{} collider {i}: rotation",
                            task.name
                        );
                        assert!(half_extents.distance(v3(size)) < 1e-7);
                    }
                    (t, s) => panic!("{} collider {i}: {t} vs {s:?}", task.name),
                }
            }
        }
    }
}
