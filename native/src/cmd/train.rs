//! `dexdeform train perception|vae|skill|bc`: train the scene model, the scene VAE, the skill model
//! and the behaviour-cloning baseline into one run folder (RUN/config.json, RUN/<stage>.safetensors, RUN/<stage>-loss.png,
//! RUN/<stage>-history.json). Checkpoints are atomic and hold the Adam state, batches depend only on
//! (seed, step), so `--resume` after a kill continues exactly from the last checkpoint.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use dexdeform_core::bc::{self, BcConfig, BcInput, BcPolicy};
use dexdeform_core::perception::checkpoint::{self, Adam};
use dexdeform_core::perception::data::{occupancy_sample, OccupancyConfig, OccupancySet, Trajectory};
use dexdeform_core::perception::{OccupancyBatch, PerceptionConfig, PointBatch, ScenePerception, SceneVae};
use dexdeform_core::rng::Pcg32;
use dexdeform_core::skill::{SkillBatch, SkillConfig, SkillEncoderKind, SkillModel};

use crate::learn;

/// Which model to train.
#[derive(clap::Subcommand)]
pub enum Stage {
    /// Triplane encoder + occupancy decoder on labelled queries (cross-entropy).
    Perception(Args),
    /// Scene VAE on the planes of a trained perception stage (MSE + β·KL).
    Vae(Args),
    /// Skill encoder, dynamics and action decoder on the VAE latents of the trajectories.
    Skill(Args),
    /// The behaviour-cloning baseline: a goal-conditioned point-cloud policy (action MSE).
    Bc(Args),
}

/// Model size presets.
#[derive(Clone, Copy, Debug, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Trains on a 2-core CPU in minutes.
    Small,
    /// The original's sizes.
    Paper,
}

/// Arguments shared by the stages.
#[derive(clap::Args, Clone)]
pub struct Args {
    /// Folder of trajectories: the project's recorded `.npz` files (`dexdeform demos`; hand points
    /// are computed by forward kinematics, cached in DATA/cache) or learning-form `.npz`/`.safetensors`.
    #[arg(long)]
    pub data: PathBuf,
    /// Run folder (all stages of one model share it).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Model sizes.
    #[arg(long, value_enum, default_value_t = Preset::Small)]
    pub preset: Preset,
    /// Training iterations (default: perception 2000, vae 2000, skill 2000, bc 2000; 1 to 10^9).
    #[arg(long, alias = "iters", value_parser = super::args::train_iters)]
    pub iterations: Option<u64>,
    /// Batch size (perception 8, vae 8, skill 16, bc 128 as the paper's BC; 1 to 4096).
    #[arg(long, value_parser = super::args::usize_in::<1, { super::args::MAX_BATCH }>)]
    pub batch: Option<usize>,
    /// Adam learning rate, finite and > 0 (perception, vae, skill 1e-3; bc 3e-4 as the paper's BC).
    #[arg(long, value_parser = super::args::positive_f64)]
    pub lr: Option<f64>,
    /// Seed of initialisation, batches and noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from RUN/<stage>.safetensors when it exists (its stored configuration, optimizer state
    /// and history); start fresh when it does not.
    #[arg(long)]
    pub resume: bool,
    /// Make this many synthetic trajectories in DATA when it holds none (0 to 100000; DATA is made
    /// when it does not exist only with this).
    #[arg(long, default_value_t = 0, value_parser = super::args::usize_in::<0, { super::args::MAX_EPISODES }>)]
    pub synthetic: usize,
    /// Fraction of trajectories held out for validation, in [0, 1).
    #[arg(long, default_value_t = 0.2, value_parser = super::args::unit_fraction)]
    pub val_fraction: f64,
    /// Iterations between validations (1 to 10^9).
    #[arg(long, default_value_t = 100, value_parser = super::args::train_iters)]
    pub validate_every: u64,
    /// Iterations between checkpoints (1 to 10^9).
    #[arg(long, default_value_t = 100, value_parser = super::args::train_iters)]
    pub checkpoint_every: u64,
    /// Skill encoder (skill stage).
    #[arg(long, value_enum, default_value_t = EncoderArg::Mlp)]
    pub skill_encoder: EncoderArg,
}

/// Skill encoder variants on the command line.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum EncoderArg {
    /// The released per-step MLP encoder.
    Mlp,
    /// The paper's LSTM.
    Lstm,
}

/// Occupancy sampling used by every stage.
pub fn occupancy_config() -> OccupancyConfig {
    OccupancyConfig::default()
}

/// Run a stage. Inputs are checked before anything is made: DATA must be an existing folder (unless
/// `--synthetic` asks for trajectories to be made there) and the run folder writable.
pub fn run(s: Stage) -> Result<()> {
    let a = match &s {
        Stage::Perception(a) | Stage::Vae(a) | Stage::Skill(a) | Stage::Bc(a) => a,
    };
    if a.synthetic == 0 {
        crate::util::ensure_input_dir(
            &a.data,
            "--data",
            " (pass a folder of trajectories, or --synthetic N to make some there)",
        )?;
    }
    anyhow::ensure!(
        a.validate_every > 0 && a.checkpoint_every > 0,
        "--validate-every and --checkpoint-every must be at least 1"
    );
    anyhow::ensure!(a.batch != Some(0), "--batch must be at least 1");
    anyhow::ensure!(
        (0.0..1.0).contains(&a.val_fraction),
        "--val-fraction {}: expected a fraction in [0, 1)",
        a.val_fraction
    );
    crate::util::ensure_writable_dir(&a.output)?;
    match s {
        Stage::Perception(a) => perception(a),
        Stage::Vae(a) => vae(a),
        Stage::Skill(a) => skill(a),
        Stage::Bc(a) => bc(a),
    }
}

fn perception_config(p: Preset) -> PerceptionConfig {
    match p {
        Preset::Small => PerceptionConfig::small(),
        Preset::Paper => PerceptionConfig::paper(),
    }
}

/// Training and validation losses over steps.
#[derive(Default, serde::Serialize, serde::Deserialize)]
struct History {
    train: Vec<(u64, f32)>,
    val: Vec<(u64, f32)>,
}

/// Whether `--resume` finds a checkpoint of `stage` to continue.
fn resuming(a: &Args, stage: &str) -> bool {
    a.resume && a.output.join(format!("{stage}.safetensors")).exists()
}

/// The shared loop: resume, step, validate, checkpoint, plot.
#[allow(clippy::too_many_arguments)]
fn train_loop(
    stage: &str,
    a: &Args,
    iters: u64,
    lr: f64,
    vm: &VarMap,
    step_fn: &mut dyn FnMut(&mut Adam, u64) -> Result<f32>,
    val_fn: &mut dyn FnMut() -> Result<f32>,
) -> Result<()> {
    let ckpt = a.output.join(format!("{stage}.safetensors"));
    let hist_path = a.output.join(format!("{stage}-history.json"));
    let mut opt = Adam::new(vm, lr)?;
    let mut hist = History::default();
    if a.resume && ckpt.exists() {
        let state = checkpoint::load(&ckpt, vm)?;
        opt.load_state(&state)?;
        if hist_path.exists() {
            let text = std::fs::read_to_string(&hist_path)
                .with_context(|| format!("reading {}", hist_path.display()))?;
            hist = serde_json::from_str(&text).with_context(|| format!("parsing {}", hist_path.display()))?;
        }
        hist.train.retain(|p| p.0 < opt.steps());
        hist.val.retain(|p| p.0 <= opt.steps());
        eprintln!("resuming {stage} from step {} ({})", opt.steps(), ckpt.display());
    } else if ckpt.exists() && !a.resume {
        bail!("{} exists: pass --resume to continue it, or choose another run folder", ckpt.display());
    }
    let save = |opt: &Adam, hist: &History| -> Result<()> {
        checkpoint::save(&ckpt, vm, &opt.state()?)?;
        crate::util::write_atomic(&hist_path, serde_json::to_string(hist)?.as_bytes())?;
        learn::plot::loss_curves(
            &a.output.join(format!("{stage}-loss.png")),
            &[(&hist.train, [31, 119, 180]), (&hist.val, [255, 127, 14])],
        )
    };
    let pb = crate::util::progress(iters, stage);
    pb.set_position(opt.steps());
    while opt.steps() < iters {
        let step = opt.steps();
        let loss = step_fn(&mut opt, step)?;
        if !loss.is_finite() {
            bail!("{stage}: loss is {loss} at step {step}");
        }
        hist.train.push((step, loss));
        let done = opt.steps();
        if done % a.validate_every == 0 || done == iters {
            let v = val_fn()?;
            hist.val.push((done, v));
            pb.suspend(|| eprintln!("{stage} step {done}: train {loss:.5} validation {v:.5}"));
        }
        if done % a.checkpoint_every == 0 || done == iters {
            save(&opt, &hist)?;
        }
        pb.set_message(format!("{stage} {loss:.4}"));
        pb.set_position(done);
    }
    pb.finish();
    save(&opt, &hist)?;
    println!("{stage}: {} steps, checkpoint {}", opt.steps(), ckpt.display());
    Ok(())
}

/// Occupancy samples of the train and validation trajectories, cached in DATA/cache.
fn occupancy_sets(a: &Args, trajs: &[(PathBuf, Trajectory)]) -> Result<(OccupancySet, OccupancySet)> {
    let oc = occupancy_config();
    let (tr, va) = learn::split(trajs, a.val_fraction);
    let mut out = Vec::new();
    for (name, part) in [("train", tr), ("val", va)] {
        let files: Vec<PathBuf> = part.iter().map(|p| p.0.clone()).collect();
        let key = learn::data_key(&files, &format!("{}|{name}|{}", serde_json::to_string(&oc)?, a.seed))?;
        let path = a.data.join("cache").join(format!("occupancy-{name}-{key}.safetensors"));
        let set = if path.exists() {
            eprintln!("reusing the {name} occupancy samples cached in {}", path.display());
            OccupancySet::from_tensors(&learn::load_tensors(&path)?, &path.display().to_string())?
        } else {
            let t: Vec<Trajectory> = part.iter().map(|p| p.1.clone()).collect();
            let set = OccupancySet::from_trajectories(&t, &oc, &mut Pcg32::new(a.seed, 2));
            learn::save_tensors(&path, &set.to_tensors()?)?;
            eprintln!("cached {} {name} occupancy samples in {}", set.samples.len(), path.display());
            set
        };
        out.push(set);
    }
    let va = out.pop().expect("two sets");
    Ok((out.pop().expect("two sets"), va))
}

fn pick(n: usize, b: usize, rng: &mut Pcg32) -> Vec<usize> {
    (0..b).map(|_| rng.below(n as u32) as usize).collect()
}

/// The learning rate of most stages unless `--lr` says otherwise.
const LR: f64 = 1e-3;

fn record(a: &Args, stage: &str, model: serde_json::Value, iters: u64, batch: usize, lr: f64) -> Result<()> {
    learn::write_config(
        &a.output,
        stage,
        serde_json::json!({
            "model": model,
            "preset": a.preset,
            "seed": a.seed,
            "iters": iters,
            "batch": batch,
            "lr": lr,
            "data": a.data.display().to_string(),
            "occupancy": occupancy_config(),
            "val_fraction": a.val_fraction,
        }),
    )
}

fn perception(a: Args) -> Result<()> {
    let dev = Device::Cpu;
    let cfg = if resuming(&a, "perception") {
        learn::stage_config(&a.output, "perception", "model")?
    } else {
        perception_config(a.preset)
    };
    let (iters, bs) = (a.iterations.unwrap_or(2000), a.batch.unwrap_or(8));
    let trajs = learn::trajectories(&a.data, a.synthetic, a.seed)?;
    let (train, val) = occupancy_sets(&a, &trajs)?;
    record(&a, "perception", serde_json::to_value(&cfg)?, iters, bs, a.lr.unwrap_or(LR))?;
    let vm = VarMap::new();
    let model = ScenePerception::new(&cfg, checkpoint::seeded_var_builder(&vm, a.seed, DType::F32, &dev))?;
    let (reso, pad) = (cfg.encoder.plane_reso, cfg.encoder.padding);
    let mut step_fn = |opt: &mut Adam, step: u64| -> Result<f32> {
        let mut rng = Pcg32::new(a.seed, 100 + step);
        let idx = pick(train.samples.len(), bs, &mut rng);
        let s: Vec<_> = idx.iter().map(|&i| &train.samples[i]).collect();
        let (loss, _) = model.loss(&OccupancyBatch::new(&s, reso, pad, &dev)?, &dev)?;
        opt.step(&loss.backward()?)?;
        Ok(loss.to_scalar()?)
    };
    let mut val_fn = || -> Result<f32> {
        let n = val.samples.len().min(32);
        let (mut tot, mut acc) = (0.0, 0.0);
        let chunks: Vec<Vec<usize>> = (0..n).collect::<Vec<_>>().chunks(bs).map(|c| c.to_vec()).collect();
        for c in &chunks {
            let s: Vec<_> = c.iter().map(|&i| &val.samples[i]).collect();
            let (l, ac) = model.loss(&OccupancyBatch::new(&s, reso, pad, &dev)?, &dev)?;
            tot += l.to_scalar::<f32>()? * c.len() as f32;
            acc += ac * c.len() as f32;
        }
        eprintln!("validation accuracy {:.4}", acc / n as f32);
        Ok(tot / n as f32)
    };
    train_loop("perception", &a, iters, a.lr.unwrap_or(LR), &vm, &mut step_fn, &mut val_fn)
}

/// The trained perception stage of a run.
fn load_perception(run: &Path, dev: &Device) -> Result<(PerceptionConfig, ScenePerception)> {
    let cfg: PerceptionConfig = learn::stage_config(run, "perception", "model")?;
    let vm = VarMap::new();
    let model = ScenePerception::new(&cfg, checkpoint::seeded_var_builder(&vm, 0, DType::F32, dev))?;
    checkpoint::load(&run.join("perception.safetensors"), &vm)?;
    Ok((cfg, model))
}

fn point_batch(samples: &[&dexdeform_core::perception::data::OccupancySample]) -> PointBatch {
    PointBatch {
        points: samples.iter().map(|s| s.points.clone()).collect(),
        labels: samples.iter().map(|s| s.labels.clone()).collect(),
    }
}

fn vae(a: Args) -> Result<()> {
    let dev = Device::Cpu;
    let (pcfg, perc) = load_perception(&a.output, &dev)?;
    let (iters, bs) = (a.iterations.unwrap_or(2000), a.batch.unwrap_or(8));
    let trajs = learn::trajectories(&a.data, a.synthetic, a.seed)?;
    let (train, val) = occupancy_sets(&a, &trajs)?;
    record(&a, "vae", serde_json::to_value(&pcfg.vae)?, iters, bs, a.lr.unwrap_or(LR))?;
    let vm = VarMap::new();
    let vae = SceneVae::new(pcfg.vae.clone(), checkpoint::seeded_var_builder(&vm, a.seed, DType::F32, &dev))?;
    let mut step_fn = |opt: &mut Adam, step: u64| -> Result<f32> {
        let mut rng = Pcg32::new(a.seed, 100 + step);
        let idx = pick(train.samples.len(), bs, &mut rng);
        let s: Vec<_> = idx.iter().map(|&i| &train.samples[i]).collect();
        let planes = perc.encoder.forward(&point_batch(&s), &dev)?.detach();
        let out = vae.forward(&planes, Some(&mut rng))?;
        let (total, mse, _) = vae.loss(&out, &planes)?;
        opt.step(&total.backward()?)?;
        Ok(mse.to_scalar()?)
    };
    let mut val_fn = || -> Result<f32> {
        let n = val.samples.len().min(32);
        let mut tot = 0.0;
        for c in (0..n).collect::<Vec<_>>().chunks(bs) {
            let s: Vec<_> = c.iter().map(|&i| &val.samples[i]).collect();
            let planes = perc.encoder.forward(&point_batch(&s), &dev)?;
            let out = vae.forward(&planes, None)?;
            tot += vae.loss(&out, &planes)?.1.to_scalar::<f32>()? * c.len() as f32;
        }
        Ok(tot / n as f32)
    };
    train_loop("vae", &a, iters, a.lr.unwrap_or(LR), &vm, &mut step_fn, &mut val_fn)
}

/// The VAE posterior mean of every frame of every trajectory, `[F][S]`, cached in the run folder.
fn latents(
    a: &Args,
    perc: &ScenePerception,
    vae: &SceneVae,
    trajs: &[(PathBuf, Trajectory)],
    dev: &Device,
) -> Result<Vec<Vec<Vec<f32>>>> {
    let files: Vec<PathBuf> = trajs.iter().map(|t| t.0.clone()).collect();
    let ck = |n: &str| std::fs::read(a.output.join(n)).map(|b| learn::digest_bytes(&b)).unwrap_or_default();
    let key = learn::data_key(
        &files,
        &format!("latents|{}|{}|{}", a.seed, ck("perception.safetensors"), ck("vae.safetensors")),
    )?;
    let path = a.output.join(format!("latents-{key}.safetensors"));
    if path.exists() {
        let m = learn::load_tensors(&path)?;
        return (0..trajs.len())
            .map(|i| {
                let t = m
                    .get(&format!("traj{i}"))
                    .with_context(|| format!("{}: missing `traj{i}`", path.display()))?;
                Ok(t.to_vec2::<f32>()?)
            })
            .collect();
    }
    let oc = OccupancyConfig { queries: 0, ..occupancy_config() };
    let mut out = Vec::new();
    let mut map = std::collections::HashMap::new();
    let pb = crate::util::progress(trajs.len() as u64, "latents");
    for (i, (_, t)) in trajs.iter().enumerate() {
        let mut rng = Pcg32::new(a.seed, 5000 + i as u64);
        let samples: Vec<_> = t
            .particles
            .iter()
            .zip(&t.hand_points)
            .map(|(p, h)| occupancy_sample(p, h, &oc, &mut rng))
            .collect();
        let mut rows = Vec::new();
        for c in samples.chunks(8) {
            let s: Vec<_> = c.iter().collect();
            let planes = perc.encoder.forward(&point_batch(&s), dev)?;
            let (mu, _) = vae.encode(&planes)?;
            rows.extend(mu.to_vec2::<f32>()?);
        }
        let (f, s) = (rows.len(), rows.first().map_or(0, Vec::len));
        map.insert(
            format!("traj{i}"),
            Tensor::from_vec(rows.iter().flatten().copied().collect::<Vec<f32>>(), (f, s), dev)?,
        );
        out.push(rows);
        pb.inc(1);
    }
    pb.finish_and_clear();
    learn::save_tensors(&path, &map)?;
    Ok(out)
}

fn skill(a: Args) -> Result<()> {
    let dev = Device::Cpu;
    let (pcfg, perc) = load_perception(&a.output, &dev)?;
    let vvm = VarMap::new();
    let vae =
        SceneVae::new(pcfg.vae.clone(), checkpoint::seeded_var_builder(&vvm, a.seed, DType::F32, &dev))?;
    checkpoint::load(&a.output.join("vae.safetensors"), &vvm)?;
    let trajs = learn::trajectories(&a.data, a.synthetic, a.seed)?;
    let act_dim = trajs[0].1.actions.first().map_or(0, Vec::len);
    let resumed = resuming(&a, "skill");
    let mut cfg: SkillConfig = if resumed {
        learn::stage_config(&a.output, "skill", "model")?
    } else {
        let mut c = match a.preset {
            Preset::Small => SkillConfig::small(act_dim),
            Preset::Paper => SkillConfig::paper(act_dim),
        };
        c.state_dim = pcfg.vae.z_dim;
        c.encoder = match a.skill_encoder {
            EncoderArg::Mlp => SkillEncoderKind::Mlp,
            EncoderArg::Lstm => SkillEncoderKind::Lstm,
        };
        c
    };
    let window = cfg.horizon * cfg.skills;
    // Steps between stored frames see the latest frame's latent; samples start where every skill
    // boundary is a stored frame (exact with stride 1; `demos` stores every 5th step, K = 10).
    let starts: Vec<Vec<usize>> =
        trajs.iter().map(|(_, t)| t.skill_starts(cfg.horizon, cfg.skills)).collect();
    let hold: Vec<Vec<usize>> = trajs.iter().map(|(_, t)| t.frame_of_step()).collect();
    for ((p, t), st) in trajs.iter().zip(&starts) {
        if st.is_empty() {
            bail!(
                "{}: no {window}-step sample whose skill boundaries (every {} steps) are stored frames \
                 ({} actions, frames at steps {:?}…)",
                p.display(),
                cfg.horizon,
                t.actions.len(),
                &t.frame_steps[..t.frame_steps.len().min(4)]
            );
        }
        if t.actions.first().map_or(0, Vec::len) != act_dim {
            bail!(
                "{}: actions have {} components, the first trajectory {act_dim}",
                p.display(),
                t.actions[0].len()
            );
        }
    }
    let lat = latents(&a, &perc, &vae, &trajs, &dev)?;
    let (iters, bs) = (a.iterations.unwrap_or(2000), a.batch.unwrap_or(16));
    let idx: Vec<usize> = (0..trajs.len()).collect();
    let (tr, va) = learn::split(&idx, a.val_fraction);
    if !resumed {
        // Standardise the latents with the training trajectories' statistics (kept on resume and
        // fine-tuning: the stage config stores them).
        let rows: Vec<&[f32]> = tr.iter().flat_map(|&t| lat[t].iter().map(Vec::as_slice)).collect();
        (cfg.state_mean, cfg.state_std) = dexdeform_core::skill::StateNorm::statistics(&rows);
        // Proprioception when every trajectory records its hand states (see `proprio_dim`).
        if trajs.iter().all(|(_, t)| !t.proprio.is_empty()) {
            let rows: Vec<&[f32]> =
                tr.iter().flat_map(|&t| trajs[t].1.proprio.iter().map(Vec::as_slice)).collect();
            let (mean, std) = dexdeform_core::skill::StateNorm::statistics(&rows);
            cfg.proprio_dim = mean.len();
            cfg.proprio_mean = mean;
            cfg.proprio_std = std.iter().map(|s| s.max(dexdeform_core::skill::PROPRIO_STD_FLOOR)).collect();
        }
    }
    if cfg.proprio_dim > 0 {
        if let Some((p, t)) =
            trajs.iter().find(|(_, t)| t.proprio.first().map_or(0, Vec::len) != cfg.proprio_dim)
        {
            bail!(
                "{}: {} proprioception values per step, the skill model takes {}",
                p.display(),
                t.proprio.first().map_or(0, Vec::len),
                cfg.proprio_dim
            );
        }
    }
    record(&a, "skill", serde_json::to_value(&cfg)?, iters, bs, a.lr.unwrap_or(LR))?;
    let vm = VarMap::new();
    let model = SkillModel::new(cfg, checkpoint::seeded_var_builder(&vm, a.seed, DType::F32, &dev))?;
    let sample = |ids: &[(usize, usize)]| -> Result<SkillBatch> {
        let acts: Vec<&[Vec<f32>]> = ids.iter().map(|&(t, s)| &trajs[t].1.actions[s..s + window]).collect();
        let sts: Vec<Vec<Vec<f32>>> = ids
            .iter()
            .map(|&(t, s)| (s..=s + window).map(|k| lat[t][hold[t][k]].clone()).collect())
            .collect();
        let sts: Vec<&[Vec<f32>]> = sts.iter().map(Vec::as_slice).collect();
        let b = SkillBatch::new(&acts, &sts, &dev)?;
        if model.config().proprio_dim == 0 {
            return Ok(b);
        }
        let p: Vec<&[Vec<f32>]> = ids.iter().map(|&(t, s)| &trajs[t].1.proprio[s..s + window]).collect();
        Ok(b.with_proprio(&p)?)
    };
    let mut step_fn = |opt: &mut Adam, step: u64| -> Result<f32> {
        let mut rng = Pcg32::new(a.seed, 100 + step);
        let ids: Vec<(usize, usize)> = (0..bs)
            .map(|_| {
                let t = tr[rng.below(tr.len() as u32) as usize];
                (t, starts[t][rng.below(starts[t].len() as u32) as usize])
            })
            .collect();
        let mut batch = sample(&ids)?;
        let noise = model.config().state_noise;
        if noise > 0.0 && !model.config().state_std.is_empty() {
            // The observation noise the planner's re-encoded scenes carry (see `state_noise`).
            let (b, t, sd) = batch.states.dims3()?;
            let std = &model.config().state_std;
            let n: Vec<f32> = (0..b * t * sd).map(|i| noise * std[i % sd] * rng.normal_f32()).collect();
            batch.states = (&batch.states + Tensor::from_vec(n, (b, t, sd), &dev)?)?;
        }
        let l = model.loss(&batch, Some(&mut rng))?;
        opt.step(&l.total.backward()?)?;
        Ok(l.total.to_scalar()?)
    };
    let mut val_fn = || -> Result<f32> {
        let ids: Vec<(usize, usize)> = va.iter().map(|&t| (t, starts[t][0])).collect();
        Ok(model.loss(&sample(&ids)?, None)?.total.to_scalar()?)
    };
    train_loop("skill", &a, iters, a.lr.unwrap_or(LR), &vm, &mut step_fn, &mut val_fn)?;
    // The library of the training episodes' skills, for the planner's candidates.
    let k = model.config().horizon;
    let mut map = std::collections::HashMap::new();
    for (i, (_, t)) in trajs.iter().enumerate() {
        let n = t.actions.len() / k;
        if n == 0 {
            continue;
        }
        let acts: Vec<f32> = t.actions[..n * k].iter().flatten().copied().collect();
        let sts: Vec<f32> = (0..n * k).flat_map(|s| lat[i][hold[i][s]].iter().copied()).collect();
        let acts = Tensor::from_vec(acts, (n, k, act_dim), &dev)?;
        let sts = Tensor::from_vec(sts, (n, k, model.config().state_dim), &dev)?;
        let (mu, _) = model.encoder.encode(&acts, &sts)?;
        map.insert(format!("episode{i}"), mu);
    }
    let path = a.output.join(super::plan::LIBRARY_FILE);
    learn::save_tensors(&path, &map)?;
    println!("skill library: {} episodes, {}", map.len(), path.display());
    Ok(())
}

/// The paper's BC learning rate (appendix: Adam 3e-4).
const BC_LR: f64 = 3e-4;

/// Validation samples of the bc stage (drawn once from the held-out trajectories).
const BC_VAL_SAMPLES: usize = 256;

fn bc(a: Args) -> Result<()> {
    let dev = Device::Cpu;
    let trajs = learn::trajectories(&a.data, a.synthetic, a.seed)?;
    let act_dim = trajs[0].1.actions.first().map_or(0, Vec::len);
    for (p, t) in &trajs {
        let n = t.actions.first().map_or(0, Vec::len);
        if t.actions.is_empty() || n != act_dim {
            bail!(
                "{}: {} actions of {n} components, the first trajectory ({}) has {act_dim}",
                p.display(),
                t.actions.len(),
                trajs[0].0.display()
            );
        }
    }
    let cfg: BcConfig = if resuming(&a, "bc") {
        learn::stage_config(&a.output, "bc", "model")?
    } else {
        match a.preset {
            Preset::Small => BcConfig::small(act_dim),
            Preset::Paper => BcConfig::paper(act_dim),
        }
    };
    if cfg.act_dim != act_dim {
        bail!(
            "{}: the bc stage predicts {} action values, the data in {} have {act_dim}",
            a.output.join("config.json").display(),
            cfg.act_dim,
            a.data.display()
        );
    }
    let (iters, bs, lr) = (a.iterations.unwrap_or(2000), a.batch.unwrap_or(128), a.lr.unwrap_or(BC_LR));
    record(&a, "bc", serde_json::to_value(&cfg)?, iters, bs, lr)?;
    let hold: Vec<Vec<usize>> = trajs.iter().map(|(_, t)| t.frame_of_step()).collect();
    let idx: Vec<usize> = (0..trajs.len()).collect();
    let (tr, va) = learn::split(&idx, a.val_fraction);
    // Every (trajectory, step) pair is one sample; batches draw them uniformly with replacement.
    let pairs = |ids: &[usize]| -> Vec<(usize, usize)> {
        ids.iter().flat_map(|&t| (0..trajs[t].1.actions.len()).map(move |s| (t, s))).collect()
    };
    let (train_pairs, val_pairs) = (pairs(&tr), pairs(&va));
    let batch = |ids: &[(usize, usize)], rng: &mut Pcg32| -> Result<(Tensor, Tensor)> {
        let mut inputs = Vec::with_capacity(ids.len());
        let mut target = Vec::with_capacity(ids.len() * act_dim);
        for &(t, s) in ids {
            inputs.push(BcInput::from_trajectory(&trajs[t].1, &hold[t], s, &cfg, rng)?);
            target.extend_from_slice(&trajs[t].1.actions[s]);
        }
        let refs: Vec<&BcInput> = inputs.iter().collect();
        Ok((bc::input_tensor(&refs, &dev)?, Tensor::from_vec(target, (ids.len(), act_dim), &dev)?))
    };
    let mut vrng = Pcg32::new(a.seed, 3);
    let val_ids: Vec<(usize, usize)> = (0..BC_VAL_SAMPLES.min(val_pairs.len()))
        .map(|_| val_pairs[vrng.below(val_pairs.len() as u32) as usize])
        .collect();
    let val_batches =
        val_ids.chunks(bs.max(1)).map(|c| Ok((c.len(), batch(c, &mut vrng)?))).collect::<Result<Vec<_>>>()?;
    eprintln!(
        "bc: {} train samples ({} trajectories), {} validation samples; {} points per input",
        train_pairs.len(),
        tr.len(),
        val_ids.len(),
        cfg.points()
    );
    let vm = VarMap::new();
    let model = BcPolicy::new(cfg.clone(), checkpoint::seeded_var_builder(&vm, a.seed, DType::F32, &dev))?;
    let mut step_fn = |opt: &mut Adam, step: u64| -> Result<f32> {
        let mut rng = Pcg32::new(a.seed, 100 + step);
        let ids: Vec<(usize, usize)> =
            (0..bs).map(|_| train_pairs[rng.below(train_pairs.len() as u32) as usize]).collect();
        let (x, y) = batch(&ids, &mut rng)?;
        let loss = model.loss(&x, &y)?;
        opt.step(&loss.backward()?)?;
        Ok(loss.to_scalar()?)
    };
    let mut val_fn = || -> Result<f32> {
        let mut tot = 0.0;
        for (n, (x, y)) in &val_batches {
            tot += model.loss(x, y)?.to_scalar::<f32>()? * *n as f32;
        }
        Ok(tot / val_ids.len().max(1) as f32)
    };
    let t0 = std::time::Instant::now();
    let start = a.resume.then(|| a.output.join("bc.safetensors")).filter(|p| p.exists());
    train_loop("bc", &a, iters, lr, &vm, &mut step_fn, &mut val_fn)?;
    if start.is_none() {
        println!(
            "bc: {iters} iterations in {:.1} s ({:.3} s per iteration, batch {bs})",
            t0.elapsed().as_secs_f64(),
            t0.elapsed().as_secs_f64() / iters.max(1) as f64
        );
    }
    Ok(())
}
