//! Algorithm 2 and every `eval` method on a tiny Folding scene: three 60-step scripted
//! demonstrations at 200 particles, models trained for 2 steps. What is tested is the bookkeeping a
//! wrong implementation would get wrong — acceptance against ε, the dataset growing by exactly the
//! accepted trajectories, resumption to the same bits, the protocol's scores and its errors — not
//! the quality of models this small.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use clap::Parser;
use dexdeform_core::io::ply;
use dexdeform_core::io::trajectory::Source;
use dexdeform_core::task::{Env, EnvParams, TaskKind};

use super::*;
use crate::cmd::eval::{self, Method};
use crate::cmd::train::{self, EncoderArg, Preset, Stage};

const PARTICLES: usize = 200;

struct Fixture {
    root: PathBuf,
    data: PathBuf,
    run: PathBuf,
    goals: PathBuf,
}

fn env() -> Env<64> {
    let params = EnvParams { particles_per_object: Some(PARTICLES), ..EnvParams::default() };
    Env::<64>::new(TaskKind::Folding, params).unwrap()
}

/// The first `steps` steps of Folding demonstration `index` of `variant`, recorded as `demos` does.
fn record(variant: &str, index: u64, steps: usize) -> dexdeform_core::io::trajectory::Trajectory {
    crate::cmd::testing::folding_demo(&mut env(), variant, index, steps)
}

fn train_args(data: &Path, run: &Path, batch: usize) -> train::Args {
    train::Args {
        data: data.to_path_buf(),
        output: run.to_path_buf(),
        preset: Preset::Small,
        iterations: Some(2),
        batch: Some(batch),
        lr: None,
        seed: 0,
        resume: false,
        synthetic: 0,
        val_fraction: 0.34,
        validate_every: 2,
        checkpoint_every: 2,
        skill_encoder: EncoderArg::Mlp,
    }
}

/// Demonstrations, a run with every stage (bc included) and one held-out goal, made once per test
/// binary.
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let root = std::env::temp_dir().join(format!("dexdeform-explore-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let (data, run, goals) = (root.join("data"), root.join("run"), root.join("goals"));
        for d in [&data, &run, &goals] {
            std::fs::create_dir_all(d).unwrap();
        }
        for i in 0..3 {
            traj::write(&data.join(format!("folding_front_{i:04}.npz")), &record("front", i, 60)).unwrap();
        }
        for s in ["perception", "vae", "skill"] {
            let a = train_args(&data, &run, 2);
            train::run(match s {
                "perception" => Stage::Perception(a),
                "vae" => Stage::Vae(a),
                _ => Stage::Skill(a),
            })
            .unwrap();
        }
        train::run(Stage::Bc(train_args(&data, &run, 8))).unwrap();
        // One goal: the final shape of a held-out demonstration index.
        let t = record("front", goals::FIRST_HELD_OUT, 60);
        let file = goals.join("goal_00.ply");
        std::fs::write(
            &file,
            ply::write(&ply::PointCloud { points: t.final_state.x.clone(), labels: t.objects }),
        )
        .unwrap();
        let g = goals::Goal {
            file,
            task: "folding".into(),
            variant: "front".into(),
            demonstration: goals::FIRST_HELD_OUT,
            translation: [0.0; 2],
            rotation: 0.0,
        };
        std::fs::write(goals.join("goals.json"), serde_json::to_vec(&[g]).unwrap()).unwrap();
        Fixture { root, data, run, goals }
    })
}

/// The small settings every call here shares: planner and refinement flags.
const SMALL: &[&str] = &[
    "--particles",
    "200",
    "--steps",
    "20", // explore_args makes it 50
    "--candidates",
    "2",
    "--skills",
    "2",
    "--goal-points",
    "64",
    "--refine-iterations",
    "2",
    "--refine-particles",
    "200",
    "--loss-points",
    "200",
];

#[derive(clap::Parser)]
struct ExploreCli {
    #[command(flatten)]
    a: Args,
}

#[derive(clap::Parser)]
struct EvalCli {
    #[command(flatten)]
    a: eval::Args,
}

/// Iterations of the planner's first plan and of its re-plans.
fn plan_iterations() -> Vec<String> {
    ["--iterations", "2", "--replan-iterations", "2"].iter().map(|s| s.to_string()).collect()
}

fn explore_args(out: &Path, extra: &[&str]) -> Args {
    let f = fixture();
    let mut v: Vec<String> =
        ["explore", "--task", "folding", "--model"].iter().map(|s| s.to_string()).collect();
    v.push(f.run.display().to_string());
    v.extend(["-o".to_string(), out.display().to_string()]);
    v.extend(
        ["--rounds", "1", "--goals-per-round", "2", "--finetune-iterations", "2"]
            .iter()
            .map(|s| s.to_string()),
    );
    // Episodes as long as the skill model's 50-step training samples (5 skills of 10 steps), so an
    // accepted one can be fine-tuned on.
    v.extend(SMALL.iter().map(|s| if *s == "20" { "50" } else { s }).map(|s| s.to_string()));
    v.extend(plan_iterations());
    v.extend(extra.iter().map(|s| s.to_string()));
    ExploreCli::try_parse_from(v).unwrap().a
}

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            out.insert(p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap());
        }
    }
    out
}

/// A goal record without its wall time (the one field that differs between runs).
fn record_without_time(p: &Path) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
    v.as_object_mut().unwrap().remove("wall_s");
    v
}

#[test]
fn exploration_accepts_below_epsilon_grows_the_dataset_by_exactly_those_and_resumes_to_the_same_bits() {
    let f = fixture();
    let base = skill_steps(&f.run).unwrap();

    // ε above any distance: both goals are accepted and the dataset grows by two explored files.
    let all = f.root.join("explore-all");
    let logs = explore(&explore_args(&all, &["--epsilon", "1e9"])).unwrap();
    assert_eq!(logs.len(), 1);
    let l = &logs[0];
    assert_eq!((l.tried, l.accepted, l.dataset), (2, 2, 5), "{l:?}");
    assert_eq!(l.skill_steps, [base, base + 2]);
    assert!((l.acceptance_rate - 1.0).abs() < 1e-12);
    let data = files(&all.join("data"));
    let explored: Vec<&String> =
        data.keys().filter(|k| k.starts_with("explored_") && k.ends_with(".npz")).collect();
    assert_eq!(explored, ["explored_r00_g00.npz", "explored_r00_g01.npz"]);
    for (g, name) in explored.iter().enumerate() {
        let t = traj::read(&all.join("data").join(name)).unwrap();
        assert_eq!(t.meta.source, Source::Explored);
        assert_eq!(t.meta.variant, "front");
        let e = &t.meta.parameters["explored"];
        assert_eq!(
            (e["round"].as_u64(), e["goal"]["file"].as_str()),
            (Some(0), Some(&*format!("rounds/r00/g{g:02}_goal.ply")))
        );
        let rec: GoalRecord =
            serde_json::from_slice(&std::fs::read(all.join(format!("rounds/r00/g{g:02}.json"))).unwrap())
                .unwrap();
        assert!(rec.accepted && rec.refined.d_final < 1e9);
        assert_eq!(e["score"]["d_final"].as_f64(), Some(rec.refined.d_final));
        assert_eq!(t.steps(), 50);
    }
    // The originals were copied unchanged; the fine-tuned model differs from the original.
    for (k, v) in files(&f.data).iter().filter(|(k, _)| k.ends_with(".npz")) {
        assert_eq!(data.get(k), Some(v), "{k}");
    }
    let skill = |d: &Path| std::fs::read(d.join("skill.safetensors")).unwrap();
    assert_ne!(skill(&all.join("model")), skill(&f.run));
    let rounds: Vec<RoundLog> =
        serde_json::from_slice(&std::fs::read(all.join("rounds.json")).unwrap()).unwrap();
    assert_eq!(rounds, logs);
    assert!(all.join("rounds.png").is_file());

    // ε below any distance: nothing is accepted, nothing is added, nothing is fine-tuned.
    let none = f.root.join("explore-none");
    let logs = explore(&explore_args(&none, &["--epsilon", "1e-12"])).unwrap();
    assert_eq!((logs[0].tried, logs[0].accepted, logs[0].dataset), (2, 0, 3));
    assert_eq!(logs[0].skill_steps, [base, base]);
    assert_eq!(skill(&none.join("model")), skill(&f.run));
    assert!(!files(&none.join("data")).keys().any(|k| k.starts_with("explored_")));
    // The planned and refined scores do not depend on ε.
    for g in 0..2 {
        let (a, b) = (
            record_without_time(&all.join(format!("rounds/r00/g{g:02}.json"))),
            record_without_time(&none.join(format!("rounds/r00/g{g:02}.json"))),
        );
        assert_eq!((&a["planned"], &a["refined"]), (&b["planned"], &b["refined"]));
    }

    // Stopped after every goal and before the fine-tuning, then started again: the same files.
    let resumed = f.root.join("explore-resumed");
    let mut calls = 0;
    while !resumed.join("rounds/r00/done.json").exists() {
        explore(&explore_args(&resumed, &["--epsilon", "1e9", "--stop-after-goals", "1"])).unwrap();
        calls += 1;
        assert!(calls <= 4, "did not finish in 4 calls");
    }
    assert_eq!(calls, 3, "two goals and the fine-tuning, one per call");
    assert_eq!(files(&resumed.join("data")), data);
    assert_eq!(skill(&resumed.join("model")), skill(&all.join("model")));
    for g in 0..2 {
        let p = format!("rounds/r00/g{g:02}.json");
        assert_eq!(record_without_time(&resumed.join(&p)), record_without_time(&all.join(&p)));
        let p = format!("rounds/r00/g{g:02}_goal.ply");
        assert_eq!(std::fs::read(resumed.join(&p)).unwrap(), std::fs::read(all.join(&p)).unwrap());
    }
    // Other arguments into a started folder are refused, naming its explore.json.
    let e = explore(&explore_args(&resumed, &["--epsilon", "2e9"])).unwrap_err().to_string();
    assert!(e.contains("explore.json") && e.contains("other settings"), "{e}");
}

#[test]
fn the_default_epsilon_is_the_median_distance_of_a_demonstration_to_its_moved_copy() {
    let f = fixture();
    let v: Vec<PathBuf> = (0..3).map(|i| f.data.join(format!("folding_front_{i:04}.npz"))).collect();
    let eps = default_epsilon(&v, 0.03, 0.3, 5).unwrap();
    assert!(eps.is_finite() && eps > 0.0, "{eps}");
    // The median of the three distances, each between a final shape and its copy moved by the
    // seeded draws (in the order the function draws them).
    let sp = dexdeform_core::metric::sinkhorn::SinkhornParams::default();
    let mut rng = Pcg32::new(5, 0xe5);
    let mut d: Vec<f64> = v
        .iter()
        .map(|p| {
            let x = traj::read(p).unwrap().final_state.x;
            let (tx, tz) = (rng.range_f32(-0.03, 0.03), rng.range_f32(-0.03, 0.03));
            let moved = goals::augment(&x, tx, tz, rng.range_f32(-0.3, 0.3));
            dexdeform_core::metric::sinkhorn::score_against(&x, &moved, 2000, &sp).unwrap()
        })
        .collect();
    d.sort_by(f64::total_cmp);
    assert_eq!(eps, d[1]);
    // Larger moves, a larger ε; none at all is refused (the goals would be the shapes themselves).
    assert!(default_epsilon(&v, 0.1, 1.0, 5).unwrap() > eps);
    let e = default_epsilon(&v, 0.0, 0.0, 5).unwrap_err().to_string();
    assert!(e.contains("--epsilon"), "{e}");
}

#[test]
fn exploration_refuses_a_run_without_a_stage_and_a_dataset_with_a_wrong_action_size() {
    let f = fixture();
    // A run folder without a trained skill stage.
    let partial = f.root.join("run-partial");
    std::fs::create_dir_all(&partial).unwrap();
    for n in ["config.json", "perception.safetensors", "vae.safetensors"] {
        std::fs::copy(f.run.join(n), partial.join(n)).unwrap();
    }
    let mut a = explore_args(&f.root.join("explore-partial"), &["--epsilon", "1"]);
    a.model = partial;
    let e = format!("{:#}", explore(&a).unwrap_err());
    assert!(e.contains("skill"), "{e}");
    assert!(!f.root.join("explore-partial/explore.json").exists());

    // A dataset holding a Folding trajectory with 13-value actions.
    let bad = f.root.join("data-bad");
    std::fs::create_dir_all(&bad).unwrap();
    for (k, v) in files(&f.data).iter().filter(|(k, _)| k.ends_with(".npz")) {
        std::fs::write(bad.join(k), v).unwrap();
    }
    let mut t = traj::read(&f.data.join("folding_front_0000.npz")).unwrap();
    let steps = t.steps();
    t.action_dim = 13;
    t.actions.truncate(steps * 13);
    let odd = bad.join("folding_front_0009.npz");
    std::fs::write(&odd, t.to_npz()).unwrap();
    let mut a = explore_args(&f.root.join("explore-bad"), &["--epsilon", "1"]);
    a.data = Some(bad);
    let e = format!("{:#}", explore(&a).unwrap_err());
    assert!(e.contains("folding_front_0009.npz") && e.contains("13"), "{e}");
    assert!(!f.root.join("explore-bad/explore.json").exists());

    // Episodes shorter than the skill model's training samples could never be learned from.
    let mut a = explore_args(&f.root.join("explore-short"), &["--epsilon", "1"]);
    a.steps = Some(20);
    let e = format!("{:#}", explore(&a).unwrap_err());
    assert!(e.contains("--steps 20") && e.contains("50-step"), "{e}");
    assert!(!f.root.join("explore-short/explore.json").exists());
}

fn eval_args(method: &str, out: &Path) -> eval::Args {
    let f = fixture();
    let mut v: Vec<String> =
        ["eval", "--task", "folding", "--method", method].iter().map(|s| s.to_string()).collect();
    v.extend(["--goals".into(), f.goals.display().to_string(), "-o".into(), out.display().to_string()]);
    v.extend(["--model".into(), f.run.display().to_string()]);
    v.extend(SMALL.iter().map(|s| s.to_string()));
    v.extend(plan_iterations());
    EvalCli::try_parse_from(v).unwrap().a
}

#[test]
fn every_eval_method_scores_a_held_out_goal_on_all_particles_and_resumes() {
    let f = fixture();
    let goal = super::super::trajopt::read_goal(&f.goals.join("goal_00.ply")).unwrap();
    for m in [
        Method::Trajopt,
        Method::TrajoptContact,
        Method::NnTrajopt,
        Method::SkillOnly,
        Method::Dexdeform,
        Method::Bc,
    ] {
        let out = f.root.join(format!("eval-{}", m.name()));
        let j = eval::evaluate(&eval_args(m.name(), &out)).unwrap();
        let ni = &j["normalized_improvement"];
        let per: Vec<f64> = ni["per_goal"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(per.len(), 1, "{}", m.name());
        assert!((0.0..=1.0).contains(&per[0]), "{}: {per:?}", m.name());
        assert_eq!(ni["mean"].as_f64(), Some(per[0]));
        assert_eq!(j["settings"]["steps"].as_u64(), Some(20));
        let o: eval::GoalOutcome = serde_json::from_value(j["outcomes"][0].clone()).unwrap();
        // The score is recomputed from the written trajectory's final shape, on all its particles.
        let t = traj::read(&o.trajectory).unwrap();
        assert_eq!(t.steps(), 20, "{}", m.name());
        assert_eq!(j["settings"]["particles"].as_u64(), Some(t.final_state.x.len() as u64), "{}", m.name());
        assert_eq!(t.final_state.x.len() % PARTICLES, 0);
        let d = super::protocol::distance(&t.final_state.x, &goal).unwrap();
        assert_eq!(d, o.score.d_final, "{}", m.name());
        let refines =
            matches!(m, Method::Trajopt | Method::TrajoptContact | Method::NnTrajopt | Method::Dexdeform);
        assert_eq!(o.before_refinement.is_some(), refines, "{}", m.name());
        if let Some([first, best]) = o.refinement_loss {
            assert!(best <= first, "{}: refinement loss {first} → {best}", m.name());
        }
        // A refinement is kept only when it brings the evaluation scene closer.
        if let Some(b) = &o.before_refinement {
            assert!(
                o.score.d_final <= b.d_final,
                "{}: {} after, {} before",
                m.name(),
                o.score.d_final,
                b.d_final
            );
        }
        assert_eq!(o.nearest.is_some(), m == Method::NnTrajopt);
        assert_eq!(o.refined_kept.is_some(), refines, "{}", m.name());
        if o.refined_kept == Some(false) {
            assert_eq!(Some(&o.score), o.before_refinement.as_ref(), "{}", m.name());
        }
        // The planning methods record their planner's rounds, covering the 20 steps.
        let plans = matches!(m, Method::SkillOnly | Method::Dexdeform);
        assert_eq!(o.planner_rounds.is_some(), plans, "{}", m.name());
        if let Some(r) = &o.planner_rounds {
            assert_eq!(r.iter().map(|r| r.executed).sum::<usize>(), 20, "{}", m.name());
        }
        assert_eq!(j["settings"]["refinement"].is_null(), !refines);
        assert!(out.join(format!("eval_{}_folding.md", m.name())).is_file());
        // Run again: the stored outcome is reused as it is.
        let again = eval::evaluate(&eval_args(m.name(), &out)).unwrap();
        assert_eq!(again["normalized_improvement"], j["normalized_improvement"], "{}", m.name());
    }
    // Skill-only and TrajOpt from zero actions differ (one plans, the other does not).
    let t = |m: &str| traj::read(&f.root.join(format!("eval-{m}/{m}_folding_00.npz"))).unwrap().actions;
    assert_ne!(t("skill-only"), t("trajopt"));
    // The whole-horizon planner: one round over the 20 steps, every candidate simulated once.
    let mut a = eval_args("skill-only", &f.root.join("eval-whole-horizon"));
    a.planner.whole_horizon = true;
    let j = eval::evaluate(&a).unwrap();
    let o: eval::GoalOutcome = serde_json::from_value(j["outcomes"][0].clone()).unwrap();
    let r = o.planner_rounds.unwrap();
    assert_eq!((r.len(), r[0].executed), (1, 20));
    assert!(!r[0].selection.is_empty());
    assert_eq!(r[0].selection[r[0].chosen], r[0].selection.iter().copied().fold(f64::INFINITY, f64::min));
}

#[test]
fn eval_refuses_training_goals_other_tasks_and_missing_stages() {
    let f = fixture();
    let bad = f.root.join("goals-bad");
    std::fs::create_dir_all(&bad).unwrap();
    let write = |g: serde_json::Value| {
        std::fs::write(bad.join("goals.json"), serde_json::to_vec(&[g]).unwrap()).unwrap()
    };
    let goal = |task: &str, demo: u64| {
        serde_json::json!({ "file": f.goals.join("goal_00.ply"), "task": task, "variant": "front",
                            "demonstration": demo, "translation": [0.0, 0.0], "rotation": 0.0 })
    };
    let run = |m: &str| {
        let mut a = eval_args(m, &f.root.join("eval-bad"));
        a.goals = bad.clone();
        format!("{:#}", eval::evaluate(&a).unwrap_err())
    };
    write(goal("folding", 3));
    let e = run("trajopt");
    assert!(e.contains("goals.json") && e.contains("training index"), "{e}");
    write(goal("bun", goals::FIRST_HELD_OUT));
    let e = run("trajopt");
    assert!(e.contains("goals.json") && e.contains("task bun"), "{e}");
    write(goal("folding", goals::FIRST_HELD_OUT));
    let empty = f.root.join("run-empty");
    std::fs::create_dir_all(&empty).unwrap();
    for m in ["skill-only", "bc"] {
        let mut a = eval_args(m, &f.root.join("eval-bad"));
        a.goals = bad.clone();
        a.model = Some(empty.clone());
        let e = format!("{:#}", eval::evaluate(&a).unwrap_err());
        assert!(e.contains("run-empty"), "{m}: {e}");
    }
}
