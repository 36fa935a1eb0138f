//! `dexdeform bench emd`: time the Sinkhorn score on two box-shaped clouds of 2,000 and 10,000
//! points. The clouds follow the recipe of `bench/anchors/geomloss_ref.py` (PCG32 seed 7, streams 1
//! and 2, uniform in two overlapping boxes), so the values compare with geomloss's in
//! `tests/fixtures/geomloss_ref.json`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use dexdeform_core::metric::{sinkhorn_divergence, SinkhornParams};
use dexdeform_core::rng::Pcg32;

/// Box of the first cloud (m), as in `bench/anchors/geomloss_ref.py`.
pub const BOX_A: [[f32; 2]; 3] = [[0.35, 0.65], [0.05, 0.15], [0.45, 0.75]];
/// Box of the second cloud (m).
pub const BOX_B: [[f32; 2]; 3] = [[0.40, 0.70], [0.05, 0.25], [0.40, 0.60]];
/// Seed of both clouds.
pub const SEED: u64 = 7;

/// Arguments of `dexdeform bench emd`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object per case.
    #[arg(long)]
    pub json: bool,
    /// Cloud sizes to time (points per cloud, each 1 to 10^7).
    #[arg(long, value_delimiter = ',', default_values_t = [2000, 10000], value_parser = crate::cmd::args::points)]
    pub points: Vec<usize>,
    /// Timed repetitions per size; the fastest is reported (1 to 10000).
    #[arg(long, default_value_t = 1, value_parser = crate::cmd::args::usize_in::<1, { crate::cmd::args::MAX_REPEAT }>)]
    pub repeat: usize,
    /// geomloss reference values (written by `bench/anchors/geomloss_ref.py`): adds geomloss's value,
    /// time and our relative difference to each case it covers.
    #[arg(long)]
    pub reference: Option<PathBuf>,
}

/// geomloss's (value, seconds) per cloud size, from the reference fixture.
fn load_reference(path: &Path) -> Result<Vec<(usize, f64, f64)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let bench = doc["bench"]
        .as_array()
        .with_context(|| format!("{}: field `bench` is not a list", path.display()))?;
    bench
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let field = |k: &str| {
                e[k].as_f64().with_context(|| format!("{}: bench[{i}].{k} is not a number", path.display()))
            };
            let seed = e["seed"].as_u64();
            anyhow::ensure!(
                seed == Some(SEED),
                "{}: bench[{i}].seed is {seed:?}, expected {SEED}",
                path.display()
            );
            Ok((field("points")? as usize, field("value")?, field("seconds")?))
        })
        .collect()
}

/// `n` points uniform in `bx`, drawn x, y, z per point from PCG32 (`seed`, `stream`).
pub fn box_cloud(n: usize, seed: u64, stream: u64, bx: &[[f32; 2]; 3]) -> Vec<[f32; 3]> {
    let mut rng = Pcg32::new(seed, stream);
    (0..n)
        .map(|_| {
            let mut p = [0.0f32; 3];
            for (k, v) in p.iter_mut().enumerate() {
                *v = rng.range_f32(bx[k][0], bx[k][1]);
            }
            p
        })
        .collect()
}

/// Run the benchmark.
pub fn run(a: Args) -> Result<()> {
    let params = SinkhornParams::default();
    let threads = rayon::current_num_threads();
    let reference = a.reference.as_deref().map(load_reference).transpose()?.unwrap_or_default();
    for &n in &a.points {
        let x = box_cloud(n, SEED, 1, &BOX_A);
        let y = box_cloud(n, SEED, 2, &BOX_B);
        let mut best = f64::INFINITY;
        let mut value = 0.0;
        for _ in 0..a.repeat.max(1) {
            let t0 = Instant::now();
            value = sinkhorn_divergence(&x, &y, &params)?;
            best = best.min(t0.elapsed().as_secs_f64() * 1e3);
        }
        let anchor = reference.iter().find(|r| r.0 == n);
        if a.json {
            let mut o = serde_json::json!({
                "bench": "emd",
                "points": n,
                "threads": threads,
                "ms": (best * 1000.0).round() / 1000.0,
                "value": value,
            });
            if let Some(&(_, v, secs)) = anchor {
                o["geomloss_value"] = v.into();
                o["geomloss_ms"] = (secs * 1e3).round().into();
                o["rel_diff"] = ((value - v).abs() / v.abs()).into();
            }
            println!("{o}");
        } else {
            println!("emd {n} x {n} points, {threads} threads: {best:.1} ms, S = {value:.9}");
        }
    }
    Ok(())
}
