//! `dexdeform bench learn`: one training step (forward, backward, Adam) of each learning model at its
//! default size and batch, on one thread, with the shapes printed so the same step can be timed in
//! another framework.

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use dexdeform_core::perception::checkpoint::{self, Adam};
use dexdeform_core::perception::data::{
    synthetic_trajectory, OccupancyConfig, OccupancySet, SyntheticConfig,
};
use dexdeform_core::perception::{OccupancyBatch, PerceptionConfig, ScenePerception, SceneVae};
use dexdeform_core::rng::Pcg32;
use dexdeform_core::skill::{SkillBatch, SkillConfig, SkillEncoderKind, SkillModel};

/// Arguments of `dexdeform bench learn`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object per case.
    #[arg(long)]
    pub json: bool,
    /// Timed steps per case (after one warm-up step); the median is reported (1 to 10000).
    #[arg(long, default_value_t = 5, value_parser = crate::cmd::args::usize_in::<1, { crate::cmd::args::MAX_REPEAT }>)]
    pub steps: usize,
    /// Action size of the skill model (26: one Shadow hand with a free base; 1 to 1024).
    #[arg(long, default_value_t = 26, value_parser = crate::cmd::args::usize_in::<1, 1024>)]
    pub act_dim: usize,
    /// Run only the cases whose name contains this (perception, vae, skill-mlp, skill-lstm).
    #[arg(long)]
    pub only: Option<String>,
}

fn time(steps: usize, f: &mut dyn FnMut() -> Result<()>) -> Result<(f64, f64)> {
    if steps == 0 {
        return Ok((f64::NAN, f64::NAN));
    }
    f()?;
    let mut v = Vec::with_capacity(steps);
    for _ in 0..steps.max(1) {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    v.sort_by(f64::total_cmp);
    Ok((v[v.len() / 2], v[0]))
}

fn report(a: &Args, case: &str, batch: usize, shapes: serde_json::Value, (median, min): (f64, f64)) {
    if a.json {
        println!(
            "{}",
            serde_json::json!({"bench": "learn", "case": case, "batch": batch, "threads": 1,
                "ms_per_step_median": median, "ms_per_step_min": min, "shapes": shapes})
        );
    } else {
        println!("{case:>12}: {median:8.1} ms/step (min {min:.1}), batch {batch}, shapes {shapes}");
    }
}

/// Run the benchmark.
pub fn run(a: Args) -> Result<()> {
    // candle sizes its matrix-product thread pool from this variable.
    std::env::set_var("RAYON_NUM_THREADS", "1");
    let dev = Device::Cpu;
    let cfg = PerceptionConfig::small();
    let oc = OccupancyConfig::default();
    let mut rng = Pcg32::new(0, 0);
    let t = synthetic_trajectory(&SyntheticConfig { frames: 8, ..Default::default() }, &mut rng);
    let set = OccupancySet::from_trajectories(&[t], &oc, &mut rng);
    let bs = 8;
    let s: Vec<_> = set.samples.iter().take(bs).collect();
    let (reso, pad) = (cfg.encoder.plane_reso, cfg.encoder.padding);

    // Perception: encoder + decoder, cross-entropy.
    let vm = VarMap::new();
    let perc = ScenePerception::new(&cfg, checkpoint::seeded_var_builder(&vm, 0, DType::F32, &dev))?;
    let mut opt = Adam::new(&vm, 1e-3)?;
    let shapes = serde_json::json!({
        "points": [bs, oc.object_points + oc.hand_points, 4], "queries": [bs, oc.queries, 3],
        "planes": [bs, 3, cfg.encoder.c_dim, reso, reso], "unet_depth": cfg.encoder.unet_depth,
        "unet_filters": cfg.encoder.unet_filters, "hidden": cfg.encoder.hidden, "decoder_hidden": cfg.decoder.hidden,
    });
    let want = |case: &str| a.only.as_deref().is_none_or(|o| case.contains(o));
    let steps = |case: &str| if want(case) { a.steps } else { 0 };
    let r = time(steps("perception"), &mut || {
        let b = OccupancyBatch::new(&s, reso, pad, &dev)?;
        let (loss, _) = perc.loss(&b, &dev)?;
        opt.step(&loss.backward()?)?;
        Ok(())
    })?;
    if want("perception") {
        report(&a, "perception", bs, shapes, r);
    }

    // Scene VAE on fixed planes (detached, as `train vae` does: no backward into the encoder).
    let planes = perc
        .encoder
        .forward(
            &dexdeform_core::perception::PointBatch {
                points: s.iter().map(|x| x.points.clone()).collect(),
                labels: s.iter().map(|x| x.labels.clone()).collect(),
            },
            &dev,
        )?
        .detach();
    let vvm = VarMap::new();
    let vae = SceneVae::new(cfg.vae.clone(), checkpoint::seeded_var_builder(&vvm, 0, DType::F32, &dev))?;
    let mut vopt = Adam::new(&vvm, 1e-3)?;
    let shapes =
        serde_json::json!({"planes": planes.dims(), "channels": cfg.vae.channels, "z": [bs, cfg.vae.z_dim]});
    let r = time(steps("vae"), &mut || {
        let out = vae.forward(&planes, Some(&mut rng))?;
        let (total, _, _) = vae.loss(&out, &planes)?;
        vopt.step(&total.backward()?)?;
        Ok(())
    })?;
    if want("vae") {
        report(&a, "vae", bs, shapes, r);
    }

    // Skill model, both encoders.
    for kind in [SkillEncoderKind::Mlp, SkillEncoderKind::Lstm] {
        let mut sc = SkillConfig::small(a.act_dim);
        sc.encoder = kind;
        let (b, nk) = (16, sc.horizon * sc.skills);
        let acts: Vec<f32> = (0..b * nk * a.act_dim).map(|_| rng.normal_f32()).collect();
        let sts: Vec<f32> = (0..b * (nk + 1) * sc.state_dim).map(|_| rng.normal_f32()).collect();
        let batch = SkillBatch {
            actions: Tensor::from_vec(acts, (b, nk, a.act_dim), &dev)?,
            states: Tensor::from_vec(sts, (b, nk + 1, sc.state_dim), &dev)?,
            proprio: None,
        };
        let shapes = serde_json::json!({"actions": batch.actions.dims(), "states": batch.states.dims(),
            "latent": sc.latent_dim, "encoder": kind, "lstm": sc.lstm, "step_mlp": sc.step_mlp,
            "dynamics_hidden": sc.dynamics_hidden, "decoder_hidden": sc.decoder_hidden});
        let svm = VarMap::new();
        let model = SkillModel::new(sc, checkpoint::seeded_var_builder(&svm, 0, DType::F32, &dev))?;
        let mut sopt = Adam::new(&svm, 1e-3)?;
        let case = match kind {
            SkillEncoderKind::Mlp => "skill-mlp",
            SkillEncoderKind::Lstm => "skill-lstm",
        };
        let r = time(steps(case), &mut || {
            let l = model.loss(&batch, Some(&mut rng))?;
            sopt.step(&l.total.backward()?)?;
            Ok(())
        })?;
        if want(case) {
            report(&a, case, b, shapes, r);
        }
    }
    Ok(())
}
