//! A mutation fuzzer for the file readers, on the stable toolchain.
//!
//! cargo-fuzz (libFuzzer) needs a nightly compiler, which these machines cannot download, so this is
//! a seeded, structure-aware mutation fuzzer without coverage feedback: every input is a seed of the
//! corpus (valid files written by our own writers, plus `tests/fuzz/corpus/<target>/`) changed by a
//! few random edits — bit flips, boundary integers written over 1, 2, 4 or 8 bytes, decimal numbers
//! in text headers replaced by huge, negative or non-finite ones, ranges deleted, duplicated or
//! spliced from another seed, truncation — and, for the `.npz` readers, by the same edits to one
//! member's `.npy` bytes inside an archive rebuilt with valid checksums (so the edits reach the array
//! parser instead of stopping at a CRC). Each input runs under `catch_unwind`; a panic, an input
//! slower than [`SLOW`], or an allocation peak above [`MEMORY_CAP`] is a finding. The same seed gives
//! the same inputs. `cargo test -p dexdeform-tests --test fuzz` runs a short pass in CI;
//! `scripts/fuzz.sh` a longer one, writing any finding to `tests/fuzz/regressions/`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use dexdeform_core::io::npz::{Npz, NpzWriter};
use dexdeform_core::rng::Pcg32;

/// An input slower than this is a finding (the readers parse kilobytes in microseconds).
pub const SLOW: Duration = Duration::from_secs(2);

/// An input still running after this is a hang: the watchdog ends the process (see [`fuzz`]).
pub const HANG: Duration = Duration::from_secs(30);

/// An input whose reader allocates more than this at once is a finding (the seeds are a few
/// kilobytes; a reader must refuse a header that claims more than the file holds before allocating).
pub const MEMORY_CAP: usize = 256 << 20;

std::thread_local! {
    // Per thread, so that tests running side by side do not see each other's allocations. Const
    // initialised without a destructor: reading them never allocates (the allocator uses them).
    static LIVE: std::cell::Cell<isize> = const { std::cell::Cell::new(0) };
    static PEAK: std::cell::Cell<isize> = const { std::cell::Cell::new(0) };
}

fn grew(by: usize) {
    let _ = LIVE.try_with(|l| {
        let now = l.get() + by as isize;
        l.set(now);
        let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
    });
}

fn shrank(by: usize) {
    let _ = LIVE.try_with(|l| l.set(l.get() - by as isize));
}

/// A global allocator that counts, per thread, the live bytes and their peak, so that the fuzzer
/// can tell how much a reader allocated for an input. Declare it in the binary that fuzzes:
/// `#[global_allocator] static A: dexdeform_tests::fuzz::Counting = dexdeform_tests::fuzz::Counting;`
pub struct Counting;

// SAFETY: every call is forwarded to the system allocator unchanged; only counters are updated.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        // SAFETY: the caller's contract is passed on to `System`.
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            grew(l.size());
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(p, l) };
        shrank(l.size());
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        // SAFETY: as above.
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            if new >= l.size() {
                grew(new - l.size());
            } else {
                shrank(l.size() - new);
            }
        }
        q
    }
}

/// A reader under test: its name (the corpus folder) and a function that parses bytes (an `Err` is
/// the expected answer to most inputs; only panics, hangs and allocation peaks are findings).
#[derive(Clone, Copy)]
pub struct Target {
    /// Name, also the folder of its corpus and regressions.
    pub name: &'static str,
    /// Parse the bytes: true when the reader accepted them (`Ok`), false when it refused them.
    pub run: fn(&[u8]) -> bool,
    /// Whether the inputs are `.npz` archives (then half of the edits go into one member).
    pub npz: bool,
}

/// What went wrong with one input.
#[derive(Clone, Debug, PartialEq)]
pub enum Problem {
    /// The reader panicked (the message).
    Panic(String),
    /// The reader took this long.
    Slow(Duration),
    /// The reader's allocation peak, in bytes, above [`MEMORY_CAP`].
    Memory(usize),
}

/// An input that went wrong, with what happened.
#[derive(Clone, Debug)]
pub struct Finding {
    /// The input.
    pub input: Vec<u8>,
    /// What happened.
    pub problem: Problem,
}

/// A fuzzing pass's counts.
#[derive(Clone, Debug, Default)]
pub struct Report {
    /// Inputs run.
    pub inputs: u64,
    /// Inputs the reader accepted (`Ok`), the rest were refused with an error.
    pub accepted: u64,
    /// Slowest input.
    pub slowest: Duration,
    /// Highest allocation peak of one input above what was live before it, bytes.
    pub peak: usize,
    /// Findings (at most the first 20 kept).
    pub findings: Vec<Finding>,
}

/// Run `t` on one input: any problem, whether the reader accepted it, its time and its allocation
/// peak (measured only when [`Counting`] is the global allocator, else 0).
pub fn check(t: &Target, input: &[u8]) -> (Option<Problem>, bool, Duration, usize) {
    quiet_panics();
    let base = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(base));
    let t0 = Instant::now();
    QUIET.with(|q| q.set(true));
    let r = catch_unwind(AssertUnwindSafe(|| (t.run)(input)));
    QUIET.with(|q| q.set(false));
    let dt = t0.elapsed();
    let peak = (PEAK.with(|p| p.get()) - base).max(0) as usize;
    let accepted = matches!(r, Ok(true));
    let problem = match r {
        Err(e) => Some(Problem::Panic(
            e.downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| e.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "non-string panic".into()),
        )),
        Ok(_) if dt > SLOW => Some(Problem::Slow(dt)),
        Ok(_) if peak > MEMORY_CAP => Some(Problem::Memory(peak)),
        Ok(_) => None,
    };
    (problem, accepted, dt, peak)
}

std::thread_local! {
    static QUIET: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Install (once) a panic hook that stays silent on a thread while it runs a fuzzed input: such a
/// panic is reported as a finding, not printed mid-run. Other panics reach the previous hook.
fn quiet_panics() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !QUIET.with(|q| q.get()) {
                previous(info)
            }
        }));
    });
}

/// Integers that sit on boundaries of the widths a header stores.
const INTERESTING: [u64; 12] = [
    0,
    1,
    2,
    0x7f,
    0xff,
    0x7fff,
    0xffff,
    0x7fff_ffff,
    0xffff_ffff,
    0x1_0000_0000,
    0x7fff_ffff_ffff_ffff,
    u64::MAX,
];

/// Decimal tokens that a text header (PLY counts, `.npy` shapes) might mishandle.
const NUMBERS: [&str; 10] = [
    "0",
    "-1",
    "18446744073709551615",
    "18446744073709551616",
    "4294967296",
    "1e30",
    "nan",
    "inf",
    "-0",
    "99999999999",
];

fn below(rng: &mut Pcg32, n: usize) -> usize {
    if n == 0 {
        0
    } else {
        (rng.next_u32() as usize) % n
    }
}

/// One random edit of `v` (`other`: a second seed to splice from).
fn edit(rng: &mut Pcg32, v: &mut Vec<u8>, other: &[u8]) {
    let n = v.len();
    match below(rng, 9) {
        0 if n > 0 => {
            let i = below(rng, n);
            v[i] ^= 1 << below(rng, 8);
        }
        1 if n > 0 => {
            let i = below(rng, n);
            v[i] = rng.next_u32() as u8;
        }
        2 if n > 0 => {
            let w = [1usize, 2, 4, 8][below(rng, 4)];
            let x = INTERESTING[below(rng, INTERESTING.len())];
            let i = below(rng, n);
            let bytes = x.to_le_bytes();
            let k = w.min(n - i);
            v[i..i + k].copy_from_slice(&bytes[..k]);
        }
        3 => {
            // Replace a decimal number of a text header.
            let starts: Vec<usize> = (0..n)
                .filter(|&i| v[i].is_ascii_digit() && (i == 0 || !v[i - 1].is_ascii_digit()))
                .take(4096)
                .collect();
            if let Some(&i) = starts.get(below(rng, starts.len())) {
                let mut j = i;
                while j < n && (v[j].is_ascii_digit() || v[j] == b'.') {
                    j += 1;
                }
                let token = NUMBERS[below(rng, NUMBERS.len())].as_bytes();
                v.splice(i..j, token.iter().copied());
            }
        }
        4 if n > 0 => {
            let i = below(rng, n);
            let len = below(rng, (n - i).min(64)) + 1;
            v.drain(i..i + len);
        }
        5 if n > 0 => {
            let i = below(rng, n);
            let len = below(rng, (n - i).min(64)) + 1;
            let chunk: Vec<u8> = v[i..i + len].to_vec();
            let at = below(rng, n + 1);
            v.splice(at..at, chunk);
        }
        6 if !other.is_empty() => {
            let i = below(rng, other.len());
            let len = below(rng, (other.len() - i).min(256)) + 1;
            let at = below(rng, n + 1);
            let end = (at + len).min(n);
            v.splice(at..end, other[i..i + len].iter().copied());
        }
        7 => v.truncate(below(rng, n + 1)),
        _ => {
            let at = below(rng, n + 1);
            let k = below(rng, 16) + 1;
            let bytes: Vec<u8> = (0..k).map(|_| rng.next_u32() as u8).collect();
            v.splice(at..at, bytes);
        }
    }
}

/// A mutated input from the corpus: 1 to 8 edits of one seed, for `.npz` targets half the time
/// inside one member of the archive (rebuilt with valid checksums).
pub fn mutate(rng: &mut Pcg32, corpus: &[Vec<u8>], npz: bool) -> Vec<u8> {
    let seed = &corpus[below(rng, corpus.len())];
    let other = &corpus[below(rng, corpus.len())];
    let edits = 1 + below(rng, 8);
    if npz && below(rng, 2) == 0 {
        if let Ok(z) = Npz::read(seed) {
            let names: Vec<&String> = z.arrays.keys().collect();
            if !names.is_empty() {
                let pick = below(rng, names.len());
                let mut w = NpzWriter::new();
                for (i, name) in names.iter().enumerate() {
                    let mut bytes = dexdeform_core::io::npy::write(&z.arrays[*name]);
                    if i == pick {
                        for _ in 0..edits {
                            edit(rng, &mut bytes, other);
                        }
                    }
                    w.add_raw(name, bytes);
                }
                return w.finish();
            }
        }
    }
    let mut v = seed.clone();
    for _ in 0..edits {
        edit(rng, &mut v, other);
    }
    v
}

/// Fuzz `t` from `corpus` (which must not be empty) with `seed` until `inputs` inputs have run or
/// `budget` has passed. Every corpus entry itself runs first.
pub fn fuzz(t: &Target, corpus: &[Vec<u8>], seed: u64, inputs: u64, budget: Duration) -> Report {
    assert!(!corpus.is_empty(), "{}: empty corpus", t.name);
    let mut rng = Pcg32::new(seed, 0xf022);
    let mut r = Report::default();
    let start = Instant::now();
    // A hang cannot be interrupted from inside: a watchdog thread ends the process if one input
    // runs longer than HANG, after writing the input where the message says.
    let current = std::sync::Arc::new(std::sync::Mutex::new((0u64, Instant::now(), Vec::<u8>::new())));
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let watchdog = {
        let (current, done, name) = (current.clone(), done.clone(), t.name);
        std::thread::spawn(move || {
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(200));
                let c = current.lock().unwrap_or_else(|e| e.into_inner());
                if c.1.elapsed() > HANG {
                    let path = std::env::temp_dir().join(format!("fuzz-hang-{name}-{}", c.0));
                    let _ = std::fs::write(&path, &c.2);
                    eprintln!(
                        "fuzz: {name}: input {} has run for over {} s (a hang); it is in {}",
                        c.0,
                        HANG.as_secs(),
                        path.display()
                    );
                    std::process::abort();
                }
            }
        })
    };
    while r.inputs < inputs && start.elapsed() < budget {
        let input = match corpus.get(r.inputs as usize) {
            Some(s) => s.clone(),
            None => mutate(&mut rng, corpus, t.npz),
        };
        {
            let mut c = current.lock().unwrap_or_else(|e| e.into_inner());
            *c = (r.inputs, Instant::now(), input.clone());
        }
        let (problem, accepted, dt, peak) = check(t, &input);
        r.inputs += 1;
        r.accepted += u64::from(accepted);
        r.slowest = r.slowest.max(dt);
        r.peak = r.peak.max(peak);
        if let Some(p) = problem.filter(|_| r.findings.len() < 20) {
            r.findings.push(Finding { input, problem: p });
        }
    }
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = watchdog.join();
    r
}

/// The readers of the core's file formats (and, with the `learn` feature, of the learning data and
/// the model checkpoints).
pub fn targets() -> Vec<Target> {
    use dexdeform_core::io;
    #[allow(unused_mut)] // pushed to with the `learn` feature
    let mut t = vec![
        Target { name: "ply", run: |b| io::ply::read(b).is_ok(), npz: false },
        Target { name: "npy", run: |b| io::npy::read(b).is_ok(), npz: false },
        Target {
            name: "npz",
            run: |b| match Npz::read(b) {
                // Every member as every dtype the readers ask for.
                Ok(z) => {
                    for name in z.arrays.keys() {
                        let _ = z.f32(name, &[None, None, None]);
                        let _ = z.u8(name, &[None]);
                    }
                    true
                }
                Err(_) => false,
            },
            npz: true,
        },
        Target { name: "trajectory", run: |b| io::trajectory::Trajectory::from_npz(b).is_ok(), npz: true },
    ];
    #[cfg(feature = "learn")]
    {
        t.push(Target {
            name: "learning-data",
            run: |b| dexdeform_core::perception::data::Trajectory::from_npz(b, "fuzz input").is_ok(),
            npz: true,
        });
        t.push(Target {
            name: "checkpoint",
            run: |b| {
                dexdeform_core::perception::checkpoint::load_bytes(b, "fuzz input", &checkpoint_vars())
                    .is_ok()
            },
            npz: false,
        });
    }
    t
}

/// The variables a fuzzed checkpoint is loaded into: two small tensors.
#[cfg(feature = "learn")]
fn checkpoint_vars() -> candle_nn::VarMap {
    use candle_core::{DType, Device};
    let vm = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let _ = vb.get_with_hints((3, 2), "layer.weight", candle_nn::init::Init::Const(0.5));
    let _ = vb.get_with_hints(4, "layer.bias", candle_nn::init::Init::Const(0.0));
    vm
}

/// A recorded Folding episode of 3 steps at 40 particles per object (a valid trajectory file).
fn recorded() -> dexdeform_core::io::trajectory::Trajectory {
    use dexdeform_core::io::trajectory::{Recorder, Source};
    use dexdeform_core::task::{Env, EnvParams, TaskKind};
    let params = EnvParams { particles_per_object: Some(40), ..EnvParams::default() };
    let mut env = Env::<64>::new(TaskKind::Folding, params).expect("the Folding scene");
    env.reset(3).expect("reset");
    let mut rec = Recorder::new(&env, "front", 3, Source::Scripted, serde_json::Value::Null, 1);
    let a = vec![0.1f32; env.action_dim()];
    for _ in 0..3 {
        env.step(&a).expect("step");
        rec.record(&env, &a);
    }
    rec.finish(&env)
}

/// Valid inputs of target `name`, made by our own writers (the corpus's first entries).
pub fn seeds(name: &str) -> Vec<Vec<u8>> {
    use dexdeform_core::io::{npy, ply};
    let cloud = |n: usize, labels: bool| ply::PointCloud {
        points: (0..n).map(|i| [i as f32 * 0.1, 0.5, -(i as f32)]).collect(),
        labels: if labels { (0..n).map(|i| (i % 3) as u8).collect() } else { Vec::new() },
    };
    match name {
        "ply" => vec![
            ply::write(&cloud(5, false)),
            ply::write(&cloud(4, true)),
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 2 3\n"
                .to_vec(),
        ],
        "npy" => vec![
            npy::write(&npy::Array::from_f32(&[3, 2], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])),
            npy::write(&npy::Array::from_u8(&[4], &[1, 2, 3, 4])),
        ],
        "npz" => {
            let mut w = NpzWriter::new();
            w.f32("x", &[2, 3], &[0.0; 6]).u8("labels", &[2], &[1, 2]);
            vec![w.finish(), include_bytes!("../../core/src/io/testdata/numpy_savez_compressed.npz").to_vec()]
        }
        "trajectory" => vec![recorded().to_npz()],
        #[cfg(feature = "learn")]
        "learning-data" => {
            let t = dexdeform_core::perception::data::Trajectory::from_recording(&recorded(), 8, 0, "seed")
                .expect("convert the seed recording");
            vec![t.to_npz()]
        }
        #[cfg(feature = "learn")]
        "checkpoint" => {
            let vm = checkpoint_vars();
            vec![dexdeform_core::perception::checkpoint::to_bytes(&vm, &Default::default(), "seed").expect("save")]
        }
        _ => Vec::new(),
    }
}
