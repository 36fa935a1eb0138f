//! `dexdeform sample`: the initial object particles of a primitive shape, as a PLY cloud.

use std::path::PathBuf;

use anyhow::Result;
use dexdeform_core::io::ply;
use dexdeform_core::rng::Pcg32;
use dexdeform_core::sampling::Solid;

/// Arguments of `dexdeform sample`.
#[derive(clap::Args)]
pub struct Args {
    /// Number of particles (1 to 10^7).
    #[arg(long, default_value_t = 10_000, value_parser = super::args::points)]
    pub count: usize,
    /// Random seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output PLY file.
    #[arg(short, long)]
    pub output: PathBuf,
}

/// Sample the Folding wrapper (cylinder r 0.16, h 0.01 at (0.5, 0.061875, 0.6); docs/reference.md "Tasks").
pub fn run(a: Args) -> Result<()> {
    let solid = Solid::Cylinder { center: [0.5, 0.061875, 0.6], radius: 0.16, half_height: 0.01 };
    let mut rng = Pcg32::new(a.seed, 0);
    let points = solid.sample(a.count, &mut rng).into_iter().map(|p| p.to_array()).collect();
    let cloud = ply::PointCloud { points, labels: vec![0; a.count] };
    crate::util::write_atomic(&a.output, &ply::write(&cloud))?;
    println!("wrote {} particles to {}", a.count, a.output.display());
    Ok(())
}
