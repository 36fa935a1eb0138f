//! Bad inputs are refused before any work starts: each command line below returns an error naming
//! the flag (and its value and range) and leaves no output behind. No simulation runs.

use std::path::{Path, PathBuf};

use super::*;

/// A fresh, empty scratch folder for one test.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dexdeform-args-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Run `line` (split on spaces; `{}` stands for `dir`) and return its error message.
fn refused(dir: &Path, line: &str) -> String {
    let args: Vec<String> =
        line.split_whitespace().map(|w| w.replace("{}", &dir.display().to_string())).collect();
    match crate::run_command_line(&args) {
        Ok(()) => panic!("accepted: dexdeform {line}"),
        Err(e) => format!("{e:#}"),
    }
}

/// `line` is refused with a message naming `flag` (and, when given, the value), and `out` (relative
/// to `dir`) does not exist afterwards.
fn check(dir: &Path, line: &str, flag: &str, value: Option<&str>, out: &str) {
    let e = refused(dir, line);
    assert!(e.contains(flag), "dexdeform {line}: the error does not name {flag}: {e}");
    if let Some(v) = value {
        assert!(e.contains(v), "dexdeform {line}: the error does not name the value {v}: {e}");
    }
    assert!(!dir.join(out).exists(), "dexdeform {line}: left {out} behind");
}

/// A small PLY cloud at `path`; `scale` multiplies the coordinates.
fn ply(path: &Path, scale: f32) {
    let points: Vec<[f32; 3]> =
        (0..40).map(|i| [0.4 + 0.005 * i as f32, 0.05, 0.5 + 0.003 * i as f32].map(|v| v * scale)).collect();
    let cloud = dexdeform_core::io::ply::PointCloud { labels: vec![0; points.len()], points };
    std::fs::write(path, dexdeform_core::io::ply::write(&cloud)).unwrap();
}

#[test]
fn zero_counts_are_refused() {
    let d = scratch("zero");
    std::fs::create_dir_all(d.join("data")).unwrap();
    for flag in ["--checkpoint-every", "--validate-every", "--batch", "--iterations"] {
        check(
            &d,
            &format!("train perception --data {{}}/data -o {{}}/run {flag} 0"),
            flag,
            Some("'0'"),
            "run",
        );
    }
    check(
        &d,
        "train perception --data {}/data -o {}/run --val-fraction 1",
        "--val-fraction",
        Some("'1'"),
        "run",
    );
    check(
        &d,
        "plan --task folding --goal g.ply --model m -o {}/p.npz --candidates 0",
        "--candidates",
        None,
        "p.npz",
    );
    check(
        &d,
        "plan --task folding --goal g.ply --model m -o {}/p.npz --execute 0",
        "--execute",
        None,
        "p.npz",
    );
    check(&d, "demos --task folding -o {}/demos --stride 0", "--stride", None, "demos");
    check(&d, "explore --task folding --model m -o {}/x --rounds 0", "--rounds", None, "x");
    check(&d, "render in.ply -o {}/a.png --width 0", "--width", None, "a.png");
    check(&d, "bench emd --points 1000,0", "--points", None, "none");
    check(&d, "eval --task folding --goals g -o {}/e --loss-points 0", "--loss-points", None, "e");
}

#[test]
fn non_finite_and_negative_numbers_are_refused() {
    let d = scratch("finite");
    check(
        &d,
        "retarget f.jsonl --task folding -o {}/a.npz --max-base-action=-1",
        "--max-base-action",
        Some("-1"),
        "a.npz",
    );
    check(
        &d,
        "retarget f.jsonl --task folding -o {}/a.npz --max-base-action NaN",
        "--max-base-action",
        Some("NaN"),
        "a.npz",
    );
    check(&d, "goals --task folding -o {}/g --translate NaN", "--translate", Some("NaN"), "g");
    check(&d, "goals --task folding -o {}/g --rotate inf", "--rotate", Some("inf"), "g");
    check(
        &d,
        "trajopt --task folding --goal g.ply -o {}/t.npz --contact NaN",
        "--contact",
        Some("NaN"),
        "t.npz",
    );
    check(&d, "trajopt --task folding --goal g.ply -o {}/t.npz --lr=-0.1", "--lr", Some("-0.1"), "t.npz");
    check(&d, "trajopt --task folding --goal g.ply -o {}/t.npz --loss l2", "--loss", Some("l2"), "t.npz");
    check(&d, "eval --task folding --goals g -o {}/e --refine-lr 0", "--refine-lr", None, "e");
    check(
        &d,
        "plan --task folding --goal g.ply --model m -o {}/p.npz --tolerance NaN",
        "--tolerance",
        None,
        "p.npz",
    );
    check(&d, "explore --task folding --model m -o {}/x --epsilon 0", "--epsilon", None, "x");
    check(&d, "render in.ply -o {}/a.png --eye 0.5,NaN,0.5", "--eye", Some("NaN"), "a.png");
    check(&d, "emd a.ply b.ply --blur 1e-39", "--blur", Some("1e-39"), "none");
    check(&d, "emd a.ply b.ply --blur=-1", "--blur", None, "none");
    check(&d, "pipeline --out {}/p --methods trajopt,magic", "--methods", Some("magic"), "p");
}

#[test]
fn indices_and_thread_counts_out_of_range_are_refused() {
    let d = scratch("range");
    // u64::MAX used to wrap to demonstration 0, a training index.
    check(
        &d,
        "goals --task folding -o {}/g --first 18446744073709551615",
        "--first",
        Some("18446744073709551615"),
        "g",
    );
    check(&d, "goals --task folding -o {}/g --first 5", "--first", Some("'5'"), "g");
    check(&d, "goals --task folding -o {}/g --count 0", "--count", None, "g");
    check(&d, "demos --task folding -o {}/d --first 18446744073709551615", "--first", None, "d");
    check(&d, "--threads 100000 sample -o {}/s.ply", "--threads", Some("100000"), "s.ply");
    check(&d, "--threads 0 sample -o {}/s.ply", "--threads", None, "s.ply");
    check(&d, "pipeline --out {}/p --demos 1", "--demos", None, "p");
    assert!(threads("1").is_ok() && threads(&max_threads().to_string()).is_ok());
    assert!(threads(&(max_threads() + 1).to_string()).is_err());
}

#[test]
fn sizes_beyond_their_caps_are_refused_before_allocating() {
    let d = scratch("sizes");
    let huge = "100000000000";
    check(&d, &format!("sample -o {{}}/s.ply --count {huge}"), "--count", Some(huge), "s.ply");
    check(
        &d,
        &format!("trajopt --task folding --goal g.ply -o {{}}/t.npz --particles {huge}"),
        "--particles",
        Some(huge),
        "t.npz",
    );
    check(
        &d,
        &format!("trajopt --task folding --goal g.ply -o {{}}/t.npz --steps {huge}"),
        "--steps",
        Some(huge),
        "t.npz",
    );
    check(
        &d,
        &format!("trajopt --task folding --goal g.ply -o {{}}/t.npz --iterations {huge}"),
        "--iterations",
        Some(huge),
        "t.npz",
    );
    check(
        &d,
        &format!("hand pose --task folding --ply {{}}/h.ply --points {huge}"),
        "--points",
        Some(huge),
        "h.ply",
    );
    check(&d, &format!("emd a.ply b.ply --subsample {huge}"), "--subsample", Some(huge), "none");
    check(&d, &format!("goals --task folding -o {{}}/g --particles {huge}"), "--particles", Some(huge), "g");
    check(
        &d,
        &format!("bc-rollout --task folding --model m --goal g.ply -o {{}}/b.json --steps {huge}"),
        "--steps",
        None,
        "b.json",
    );
    check(&d, &format!("train bc --data {{}} -o {{}}/run --batch {huge}"), "--batch", Some(huge), "run");
    // The range is in the message.
    let e = refused(&d, &format!("sample -o {{}}/s.ply --count {huge}"));
    assert!(e.contains("1 to 10000000"), "{e}");
}

#[test]
fn far_points_make_the_score_an_error_not_a_hang() {
    let d = scratch("emd");
    ply(&d.join("a.ply"), 1.0);
    ply(&d.join("far.ply"), 1e30);
    let e = refused(&d, "emd {}/a.ply {}/far.ply");
    assert!(e.contains("diameter"), "{e}");
}

#[test]
fn a_missing_data_folder_is_an_error_and_nothing_is_made() {
    let d = scratch("data");
    let e = refused(&d, "train perception --data {}/dta -o {}/run");
    assert!(e.contains("--data") && e.contains("no such folder"), "{e}");
    assert!(!d.join("dta").exists() && !d.join("run").exists());
    let e = refused(&d, "explore --task folding --model {}/m --data {}/dta -o {}/x");
    assert!(!d.join("dta").exists() && !d.join("x").exists(), "{e}");
}

#[test]
fn an_unwritable_output_is_found_before_the_compute() {
    let d = scratch("output");
    ply(&d.join("g.ply"), 1.0);
    std::fs::write(d.join("file"), b"").unwrap();
    // The output's folder is a file: refused before the simulator is built.
    let e = refused(&d, "trajopt --task folding --goal {}/g.ply -o {}/file/t.npz --iterations 1");
    assert!(e.contains("file"), "{e}");
    std::fs::create_dir_all(d.join("data")).unwrap();
    let e = refused(&d, "train perception --data {}/data -o {}/file/run");
    assert!(e.contains("is an existing file") || e.contains("output folder"), "{e}");
    assert!(std::fs::read_dir(d.join("data")).unwrap().next().is_none(), "nothing written into --data");
    // An output that is an existing folder.
    let e = refused(&d, "trajopt --task folding --goal {}/g.ply -o {}/data --iterations 1");
    assert!(e.contains("existing folder"), "{e}");
}

#[test]
fn every_default_is_in_its_range() {
    // Defaults go through the same parsers: a command line with every flag left at its default
    // must parse, for every subcommand.
    use clap::{CommandFactory, Parser};
    crate::Cli::command().debug_assert();
    for line in [
        "sample -o s.ply",
        "emd a.ply b.ply",
        "goals --task folding -o g",
        "retarget f.jsonl --task folding -o a.npz",
        "trajopt --task folding --goal g.ply -o t.npz",
        "demos --task folding -o d",
        "render in.ply -o a.png",
        "train perception --data d -o r",
        "train bc --data d -o r",
        "eval --task folding --goals g -o e",
        "explore --task folding --model m -o x",
        "plan --task folding --goal g.ply --model m -o p.npz",
        "bc-rollout --task folding --model m --goal g.ply",
        "pipeline",
        "bench mpm",
        "bench emd",
        "bench env",
        "bench learn",
        "bench plan",
        "hand pose --task folding",
        "table --results r -o t",
        "--threads 1 sample -o s.ply",
    ] {
        let args = std::iter::once("dexdeform").chain(line.split_whitespace());
        if let Err(e) = crate::Cli::try_parse_from(args) {
            panic!("dexdeform {line}: {e}");
        }
    }
}

#[test]
fn help_shows_the_ranges() {
    use clap::CommandFactory;
    let mut cmd = crate::Cli::command();
    let help = cmd.find_subcommand_mut("trajopt").unwrap().render_long_help().to_string();
    assert!(help.contains("1 to 10^7") && help.contains("0 to 10^6"), "{help}");
}

/// The command `line` parses to (panics, naming the line, when it does not parse).
fn parsed(line: &str) -> crate::Command {
    use clap::Parser;
    let args = std::iter::once("dexdeform").chain(line.split_whitespace());
    crate::Cli::try_parse_from(args).unwrap_or_else(|e| panic!("dexdeform {line}: {e}")).command
}

#[test]
fn old_spellings_parse_as_the_new_ones_and_closed_sets_list_their_values() {
    use crate::cmd::eval::Method;
    use crate::cmd::train::Stage;
    use crate::Command;
    use dexdeform_core::task::TaskKind;

    // (a) Every old spelling is a hidden alias of the new one, with the same value.
    let train = |l: &str| match parsed(&format!("train skill --data d -o r {l}")) {
        Command::Train(Stage::Skill(a)) => a.iterations,
        _ => unreachable!(),
    };
    assert_eq!(train("--iters 5"), Some(5));
    assert_eq!(train("--iters 5"), train("--iterations 5"));
    let pipeline = |l: &str| match parsed(&format!("pipeline {l}")) {
        Command::Pipeline(a) => a,
        _ => unreachable!(),
    };
    for (old, new) in [("--out", "-o"), ("--out", "--output")] {
        assert_eq!(pipeline(&format!("{old} x/y")).output, pipeline(&format!("{new} x/y")).output);
    }
    assert_eq!(pipeline("--out x/y").output, PathBuf::from("x/y"));
    assert_eq!(pipeline("").output, PathBuf::from("out"), "the default is kept");
    let (old, new) = (
        pipeline("--train-iters 7 --skill-iters 8 --finetune-iters 9 --bc-iters 10"),
        pipeline("--train-iterations 7 --skill-iterations 8 --finetune-iterations 9 --bc-iterations 10"),
    );
    let iterations = |a: &crate::cmd::pipeline::Args| {
        [a.train_iterations, a.skill_iterations, a.finetune_iterations, a.bc_iterations]
    };
    assert_eq!(iterations(&old), [7, 8, 9, 10]);
    assert_eq!(iterations(&old), iterations(&new));
    let hand = |l: &str| match parsed(&format!("hand pose --task folding {l}")) {
        Command::Hand(crate::cmd::hand::Hand::Pose(a)) => a.output,
        _ => unreachable!(),
    };
    assert_eq!(hand("--ply h.ply"), Some(PathBuf::from("h.ply")));
    assert_eq!(hand("--ply h.ply"), hand("-o h.ply"));

    // The closed sets keep their kebab-case spellings.
    assert_eq!(pipeline("").methods, [Method::Trajopt, Method::SkillOnly, Method::Dexdeform]);
    assert_eq!(
        pipeline("--methods dexdeform,skill-only,nn-trajopt,trajopt,trajopt-contact,bc").methods,
        [
            Method::Dexdeform,
            Method::SkillOnly,
            Method::NnTrajopt,
            Method::Trajopt,
            Method::TrajoptContact,
            Method::Bc
        ]
    );
    for m in ["dexdeform", "skill-only", "nn-trajopt", "trajopt", "trajopt-contact", "bc"] {
        match parsed(&format!("eval --method {m} --task folding --goals g -o e")) {
            Command::Eval(a) => assert_eq!(a.method.name(), m),
            _ => unreachable!(),
        }
    }
    let trajopt = |l: &str| match parsed(&format!("trajopt --goal g.ply -o t.npz {l}")) {
        Command::Trajopt(a) => a,
        _ => unreachable!(),
    };
    assert_eq!(trajopt("--task rope").loss, crate::cmd::trajopt::Loss::Sinkhorn);
    assert_eq!(trajopt("--task rope --loss shape").loss, crate::cmd::trajopt::Loss::Shape);
    let d = dexdeform_core::task::trajopt::TrajOptParams::default();
    let t = trajopt("--task rope");
    assert_eq!((t.iterations, t.lr, t.contact), (d.iterations, d.lr, d.contact));
    match parsed("bench mpm --scenes rope") {
        Command::Bench(crate::cmd::bench::Bench::Mpm(a)) => {
            assert_eq!(a.scenes, [crate::cmd::bench::mpm::BenchScene::Rope])
        }
        _ => unreachable!(),
    }
    // Every task name parses, to its kind, in every command that takes --task.
    for kind in TaskKind::ALL {
        let n = kind.name();
        let kinds = [
            match parsed(&format!("goals --task {n} -o g")) {
                Command::Goals(a) => a.task.kind(),
                _ => unreachable!(),
            },
            match parsed(&format!("demos --task {n} -o d")) {
                Command::Demos(a) => a.task.kind(),
                _ => unreachable!(),
            },
            match parsed(&format!("eval --task {n} --goals g -o e")) {
                Command::Eval(a) => a.task.kind(),
                _ => unreachable!(),
            },
            match parsed(&format!("explore --task {n} --model m -o x")) {
                Command::Explore(a) => a.task.kind(),
                _ => unreachable!(),
            },
            match parsed(&format!("plan --task {n} --goal g.ply --model m -o p.npz")) {
                Command::Plan(a) => a.task.kind(),
                _ => unreachable!(),
            },
            match parsed(&format!("bc-rollout --task {n} --model m --goal g.ply")) {
                Command::BcRollout(a) => a.task.kind(),
                _ => unreachable!(),
            },
            match parsed(&format!("retarget f.jsonl --task {n} -o a.npz")) {
                Command::Retarget(a) => a.task.kind(),
                _ => unreachable!(),
            },
            match parsed(&format!("hand pose --task {n}")) {
                Command::Hand(crate::cmd::hand::Hand::Pose(a)) => a.task.kind(),
                _ => unreachable!(),
            },
            pipeline(&format!("--task {n}")).task.0,
            trajopt(&format!("--task {n}")).task.kind(),
        ];
        assert!(kinds.iter().all(|k| *k == kind), "{n}: {kinds:?}");
    }

    // (b) An unknown task or method is refused, with the valid values listed.
    let d = scratch("grammar");
    let tasks = "folding, rope, bun, dumpling, wrap, flip";
    for line in [
        "goals --task pizza -o {}/g",
        "eval --task pizza --goals g -o {}/g",
        "trajopt --task Folding --goal g.ply -o {}/g",
        "pipeline -o {}/g --task pizza",
        "bench env --task pizza",
    ] {
        let e = refused(&d, line);
        assert!(e.contains("--task") && e.contains(tasks), "dexdeform {line}: {e}");
        assert!(!d.join("g").exists());
    }
    let methods = "dexdeform, skill-only, nn-trajopt, trajopt, trajopt-contact, bc";
    for line in
        ["eval --method magic --task folding --goals g -o {}/g", "pipeline -o {}/g --methods trajopt,magic"]
    {
        let e = refused(&d, line);
        assert!(e.contains("magic") && e.contains(methods), "dexdeform {line}: {e}");
        assert!(!d.join("g").exists());
    }
    let e = refused(&d, "trajopt --task folding --goal g.ply -o {}/g --loss l2");
    assert!(e.contains("l2") && e.contains("sinkhorn") && e.contains("shape"), "{e}");

    // (c) A variant the task does not have is refused, naming the task's variants; nothing is made.
    for (line, valid) in [
        ("goals --task folding --variant up -o {}/g", "front, back, left, right"),
        ("demos --task folding --variant up -o {}/g", "front, back, left, right"),
        ("goals --task rope --variant front -o {}/g", "default"),
        ("pipeline -o {}/g --variant up", "front, back, left, right"),
    ] {
        let e = refused(&d, line);
        assert!(e.contains("--variant") && e.contains(valid), "dexdeform {line}: {e}");
        assert!(!d.join("g").exists(), "dexdeform {line}: made its output");
    }
}
