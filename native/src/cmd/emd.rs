//! `dexdeform emd A.ply B.ply`: the Sinkhorn score (geomloss `SamplesLoss("sinkhorn", p=1,
//! blur=1e-4)`) between two PLY point clouds.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use dexdeform_core::io::ply;
use dexdeform_core::metric::{sinkhorn_divergence, subsample, SinkhornParams};

/// Arguments of `dexdeform emd`.
#[derive(clap::Args)]
pub struct Args {
    /// First point cloud (PLY).
    pub a: PathBuf,
    /// Second point cloud (PLY).
    pub b: PathBuf,
    /// Print `{"sinkhorn": …, "points": [n_a, n_b]}`.
    #[arg(long)]
    pub json: bool,
    /// Use at most this many points of each cloud, drawn without replacement (1 to 10^7).
    #[arg(long, value_parser = super::args::points)]
    pub subsample: Option<usize>,
    /// Seed of the subsampling (cloud B uses seed + 1).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Target blur radius (m); ε = blur for p = 1. At least 1e-12.
    #[arg(long, default_value_t = SinkhornParams::default().blur, value_parser = super::args::blur)]
    pub blur: f64,
}

fn load(path: &Path) -> Result<Vec<[f32; 3]>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let cloud = ply::read(&bytes).with_context(|| format!("parsing {}", path.display()))?;
    anyhow::ensure!(!cloud.points.is_empty(), "{} has no points", path.display());
    if let Some(i) = cloud.points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        anyhow::bail!("{}: vertex {i} has a non-finite coordinate", path.display());
    }
    Ok(cloud.points)
}

/// Run the command.
pub fn run(a: Args) -> Result<()> {
    let mut xa = load(&a.a)?;
    let mut xb = load(&a.b)?;
    if let Some(n) = a.subsample {
        anyhow::ensure!(n > 0, "--subsample must be at least 1");
        xa = subsample(&xa, n, a.seed);
        xb = subsample(&xb, n, a.seed.wrapping_add(1));
    }
    let params = SinkhornParams { blur: a.blur, ..SinkhornParams::default() };
    let s = sinkhorn_divergence(&xa, &xb, &params)
        .with_context(|| format!("Sinkhorn divergence between {} and {}", a.a.display(), a.b.display()))?;
    if a.json {
        println!("{}", serde_json::json!({ "sinkhorn": s, "points": [xa.len(), xb.len()] }));
    } else {
        println!("sinkhorn {s:.9} ({} vs {} points)", xa.len(), xb.len());
    }
    Ok(())
}
