//! Value parsers for the command line's numeric flags: each flag's range is enforced when the
//! arguments are parsed, before any work starts, and a refusal names the flag (clap adds it), the
//! value and the range. Used as `#[arg(value_parser = args::usize_in::<1, { args::MAX_STEPS }>)]`;
//! every flag's range is in its `--help` line.
//!
//! The size caps refuse absurd values before anything is allocated:
//! - [`MAX_PARTICLES`] 10^7 particles per object: a thousand times the largest task's 10,000, about
//!   1 GB of particle state (position, velocity, C, F) per scene;
//! - [`MAX_STEPS`] 10^6 environment steps: thousands of times a task's horizon (150–300);
//! - [`MAX_POINTS`] 10^7 points per cloud: a thousand times the full scenes' clouds;
//! - [`MAX_ITERATIONS`] 10^6 optimiser iterations (seconds each through the simulator: weeks);
//! - [`MAX_TRAIN_ITERS`] 10^9 training steps (at 10 ms a step: four months).

/// Particles per object, at most.
pub const MAX_PARTICLES: usize = dexdeform_core::task::MAX_PARTICLES_PER_OBJECT;
/// Environment steps, at most.
pub const MAX_STEPS: usize = 1_000_000;
/// Points per cloud, at most.
pub const MAX_POINTS: usize = 10_000_000;
/// Adam iterations of a trajectory optimisation or a plan, at most.
pub const MAX_ITERATIONS: usize = dexdeform_core::task::trajopt::MAX_ITERATIONS;
/// Training iterations (and validation / checkpoint intervals), at most.
pub const MAX_TRAIN_ITERS: u64 = 1_000_000_000;
/// Demonstrations, goals, rounds and other counts of whole episodes, at most (each is at least one
/// simulated episode: seconds to minutes).
pub const MAX_EPISODES: usize = 100_000;
/// Batch size of a training step, at most: 4,096 (32 × the largest default, BC's 128).
pub const MAX_BATCH: usize = 4096;
/// Image width or height in pixels, at most (8192² RGBA is 256 MiB).
pub const MAX_PIXELS: usize = 8192;
/// Candidate sequences, skills per sequence and similar planner counts, at most.
pub const MAX_PLAN_COUNT: usize = dexdeform_core::plan::MAX_PLAN_COUNT;
/// Timed repetitions of a benchmark, at most.
pub const MAX_REPEAT: usize = 10_000;

fn parse<T: std::str::FromStr>(s: &str, what: &str) -> Result<T, String> {
    s.trim().parse::<T>().map_err(|_| format!("{s:?} is not {what}"))
}

/// A `usize` in `LO..=HI`.
pub fn usize_in<const LO: usize, const HI: usize>(s: &str) -> Result<usize, String> {
    let v: usize = parse(s, "a whole number ≥ 0")?;
    if (LO..=HI).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is outside the allowed range {LO} to {HI}"))
    }
}

/// A `u64` in `LO..=HI`.
pub fn u64_in<const LO: u64, const HI: u64>(s: &str) -> Result<u64, String> {
    let v: u64 = parse(s, "a whole number ≥ 0")?;
    if (LO..=HI).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is outside the allowed range {LO} to {HI}"))
    }
}

/// A count of at least 1 (and at most [`MAX_EPISODES`]).
pub fn positive_usize(s: &str) -> Result<usize, String> {
    usize_in::<1, MAX_EPISODES>(s)
}

/// Particles per object: 1 to [`MAX_PARTICLES`].
pub fn particles(s: &str) -> Result<usize, String> {
    usize_in::<1, MAX_PARTICLES>(s)
}

/// Environment steps: 1 to [`MAX_STEPS`].
pub fn steps(s: &str) -> Result<usize, String> {
    usize_in::<1, MAX_STEPS>(s)
}

/// Points per cloud: 1 to [`MAX_POINTS`].
pub fn points(s: &str) -> Result<usize, String> {
    usize_in::<1, MAX_POINTS>(s)
}

/// Points per cloud where 0 means "all of them": 0 to [`MAX_POINTS`].
pub fn points_or_all(s: &str) -> Result<usize, String> {
    usize_in::<0, MAX_POINTS>(s)
}

/// A planner count (candidates, skills, executed skills): 1 to [`MAX_PLAN_COUNT`].
pub fn plan_count(s: &str) -> Result<usize, String> {
    usize_in::<1, MAX_PLAN_COUNT>(s)
}

/// Optimiser iterations, 0 allowed (evaluate the start only): 0 to [`MAX_ITERATIONS`].
pub fn iterations(s: &str) -> Result<usize, String> {
    usize_in::<0, MAX_ITERATIONS>(s)
}

/// Training iterations or intervals: 1 to [`MAX_TRAIN_ITERS`].
pub fn train_iters(s: &str) -> Result<u64, String> {
    u64_in::<1, MAX_TRAIN_ITERS>(s)
}

/// A finite `f64`.
pub fn finite_f64(s: &str) -> Result<f64, String> {
    let v: f64 = parse(s, "a number")?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{v} is not a finite number"))
    }
}

/// A finite `f32` (the value must also be finite once rounded to f32).
pub fn finite_f32(s: &str) -> Result<f32, String> {
    let v = finite_f64(s)?;
    let w = v as f32;
    if w.is_finite() {
        Ok(w)
    } else {
        Err(format!("{v} does not fit a 32-bit float (at most {:e} in magnitude)", f32::MAX))
    }
}

/// A finite `f64` ≥ 0.
pub fn non_negative_f64(s: &str) -> Result<f64, String> {
    let v = finite_f64(s)?;
    if v >= 0.0 {
        Ok(v)
    } else {
        Err(format!("{v} is negative; expected a finite number ≥ 0"))
    }
}

/// A finite `f32` ≥ 0.
pub fn non_negative_f32(s: &str) -> Result<f32, String> {
    let v = finite_f32(s)?;
    if v >= 0.0 {
        Ok(v)
    } else {
        Err(format!("{v} is negative; expected a finite number ≥ 0"))
    }
}

/// A finite `f64` > 0.
pub fn positive_f64(s: &str) -> Result<f64, String> {
    let v = finite_f64(s)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(format!("{v}: expected a finite number > 0"))
    }
}

/// A finite `f32` > 0.
pub fn positive_f32(s: &str) -> Result<f32, String> {
    let v = finite_f32(s)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(format!("{v}: expected a finite number > 0"))
    }
}

/// A fraction in [0, 1).
pub fn unit_fraction(s: &str) -> Result<f64, String> {
    let v = finite_f64(s)?;
    if (0.0..1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is outside [0, 1)"))
    }
}

/// A length in simulation units (the scene is the unit cube): finite, in [0, 1].
pub fn unit_length(s: &str) -> Result<f32, String> {
    let v = finite_f32(s)?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is outside [0, 1] (simulation units: the scene is the unit cube)"))
    }
}

/// An angle magnitude in radians: finite, in [0, 2π].
pub fn angle(s: &str) -> Result<f32, String> {
    let v = finite_f32(s)?;
    if (0.0..=core::f32::consts::TAU).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is outside [0, 2π] radians"))
    }
}

/// A Sinkhorn blur radius (metres): finite and at least [`dexdeform_core::metric::sinkhorn::MIN_BLUR`].
pub fn blur(s: &str) -> Result<f64, String> {
    let min = dexdeform_core::metric::sinkhorn::MIN_BLUR;
    let v = finite_f64(s)?;
    if v >= min {
        Ok(v)
    } else {
        Err(format!("{v:e}: expected a finite blur ≥ {min:e} m"))
    }
}

/// Most worker threads: four per available core (more only adds scheduling).
pub fn max_threads() -> usize {
    4 * std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// A worker-thread count: 1 to [`max_threads`].
pub fn threads(s: &str) -> Result<usize, String> {
    let v: usize = parse(s, "a whole number ≥ 1")?;
    let hi = max_threads();
    if (1..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is outside the allowed range 1 to {hi} (4 × the {} available cores)", hi / 4))
    }
}

#[cfg(test)]
mod tests;
