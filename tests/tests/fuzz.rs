//! Fuzzing the file readers (see `dexdeform_tests::fuzz`): every reader gets its corpus (the valid
//! seeds our writers make, and `tests/fuzz/corpus/<target>/`) and then mutated inputs; no input may
//! panic, take longer than `fuzz::SLOW` or allocate more than `fuzz::MEMORY_CAP`. Every file in
//! `tests/fuzz/regressions/<target>/` (inputs that once went wrong) must pass too.
//!
//! A short pass by default (CI); `FUZZ_SECONDS=<s> FUZZ_SEED=<n>` for a longer one
//! (`scripts/fuzz.sh`), which writes its findings to `tests/fuzz/findings/<target>/`.
#![cfg(not(target_family = "wasm"))]

use std::path::{Path, PathBuf};
use std::time::Duration;

use dexdeform_tests::fuzz::{self, Counting, Problem, Target};

#[global_allocator]
static ALLOC: Counting = Counting;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz")
}

fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut v: Vec<(PathBuf, Vec<u8>)> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_file()).collect::<Vec<_>>())
        .unwrap_or_default()
        .into_iter()
        .map(|p| {
            let b = std::fs::read(&p).unwrap();
            (p, b)
        })
        .collect();
    v.sort();
    v
}

fn env_u64(name: &str) -> Option<u64> {
    std::env::var(name).ok().map(|v| v.parse().unwrap_or_else(|_| panic!("{name}={v}: not a whole number")))
}

fn corpus(t: &Target) -> Vec<Vec<u8>> {
    let mut c = fuzz::seeds(t.name);
    assert!(!c.is_empty(), "{}: no seeds", t.name);
    // The generated seeds must be valid: the fuzzer starts from inputs the reader accepts.
    for (i, s) in c.iter().enumerate() {
        assert!((t.run)(s), "{}: seed {i} is refused", t.name);
    }
    c.extend(files(&root().join("corpus").join(t.name)).into_iter().map(|(_, b)| b));
    c
}

#[test]
fn the_readers_survive_mutated_inputs() {
    let seconds = env_u64("FUZZ_SECONDS");
    let seed = env_u64("FUZZ_SEED").unwrap_or(0);
    // CI: 3,000 inputs per reader (a few seconds in all); FUZZ_SECONDS: that long per reader.
    let (inputs, budget) = match seconds {
        Some(s) => (u64::MAX, Duration::from_secs(s)),
        None => (3000, Duration::from_secs(60)),
    };
    let mut failed = Vec::new();
    for t in fuzz::targets() {
        let c = corpus(&t);
        let r = fuzz::fuzz(&t, &c, seed, inputs, budget);
        println!(
            "{}: {} inputs ({} accepted), slowest {:.1} ms, peak allocation {:.1} KiB, {} findings",
            t.name,
            r.inputs,
            r.accepted,
            r.slowest.as_secs_f64() * 1e3,
            r.peak as f64 / 1024.0,
            r.findings.len()
        );
        assert!(r.inputs >= c.len() as u64);
        if seconds.is_some() {
            // The long run keeps the generated seeds in the repository's corpus.
            let dir = root().join("corpus").join(t.name);
            std::fs::create_dir_all(&dir).unwrap();
            for (i, s) in fuzz::seeds(t.name).iter().enumerate() {
                let p = dir.join(format!("seed-{i:02}"));
                if !p.exists() {
                    std::fs::write(p, s).unwrap();
                }
            }
            let dir = root().join("findings").join(t.name);
            for (i, f) in r.findings.iter().enumerate() {
                std::fs::create_dir_all(&dir).unwrap();
                std::fs::write(dir.join(format!("seed{seed}-{i:02}")), &f.input).unwrap();
            }
        }
        for f in &r.findings {
            failed.push(format!("{}: {:?} ({} bytes)", t.name, f.problem, f.input.len()));
        }
    }
    assert!(failed.is_empty(), "findings:\n{}", failed.join("\n"));
}

#[test]
fn every_regression_input_is_refused_or_read_without_a_problem() {
    let mut n = 0;
    for t in fuzz::targets() {
        for (p, b) in files(&root().join("regressions").join(t.name)) {
            let (problem, _, _, _) = fuzz::check(&t, &b);
            assert_eq!(problem, None, "{}", p.display());
            n += 1;
        }
    }
    println!("{n} regression inputs");
}

#[test]
fn the_fuzzer_finds_a_planted_panic_and_a_planted_allocation() {
    // A reader that panics on a byte the mutations can write, and one that allocates what a header
    // claims: the fuzzer must report both (else a clean pass would prove nothing).
    let panics =
        Target { name: "planted-panic", run: |b| b.first() != Some(&0xff) || panic!("planted"), npz: false };
    let r = fuzz::fuzz(&panics, &[vec![1, 2, 3, 4]], 1, 3000, Duration::from_secs(30));
    assert!(r.findings.iter().any(|f| f.problem == Problem::Panic("planted".into())), "{r:?}");
    let allocates = Target {
        name: "planted-allocation",
        run: |b| {
            let claimed = b.first().map_or(0, |&n| usize::from(n)) << 21;
            let v = vec![1u8; claimed];
            std::hint::black_box(&v);
            true
        },
        npz: false,
    };
    let (problem, _, _, peak) = fuzz::check(&allocates, &[200]);
    assert_eq!(problem, Some(Problem::Memory(peak)));
    assert!(peak >= 200 << 21);
    assert_eq!(fuzz::check(&allocates, &[1]).0, None);
}
