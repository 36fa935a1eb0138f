//! `dexdeform bench emd`: time the Sinkhorn score on two box-shaped clouds of 2,000 and 10,000
//! points. The clouds follow the recipe of `bench/anchors/geomloss_ref.py` (PCG32 seed 7, streams 1
//! and 2, uniform in two overlapping boxes), so the values compare with geomloss's in
//! `tests/fixtures/geomloss_ref.json`.

use std::time::Instant;

use anyhow::Result;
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
    /// Cloud sizes to time (points per cloud).
    #[arg(long, value_delimiter = ',', default_values_t = [2000, 10000])]
    pub points: Vec<usize>,
    /// Timed repetitions per size; the fastest is reported.
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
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
        if a.json {
            println!(
                "{}",
                serde_json::json!({
                    "bench": "emd",
                    "points": n,
                    "threads": threads,
                    "ms": (best * 1000.0).round() / 1000.0,
                    "value": value,
                })
            );
        } else {
            println!("emd {n} x {n} points, {threads} threads: {best:.1} ms, S = {value:.9}");
        }
    }
    Ok(())
}
