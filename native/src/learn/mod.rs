//! Shared pieces of the learning commands: the data folder, caches, run folders and loss plots.

pub mod plot;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use dexdeform_core::perception::data::{synthetic_trajectory, SyntheticConfig, Trajectory};
use dexdeform_core::rng::Pcg32;

/// Write named tensors as `.safetensors` atomically (`util::write_atomic`: a synced temporary file
/// in the same folder, then a rename; candle's own writer left the file owner-only, mode 0600).
pub fn save_tensors(path: &Path, map: &HashMap<String, Tensor>) -> Result<()> {
    let bytes = dexdeform_core::perception::checkpoint::to_bytes(
        &candle_nn::VarMap::new(),
        map,
        &path.display().to_string(),
    )?;
    crate::util::write_atomic(path, &bytes)
}

/// Read named tensors from a `.safetensors` file.
pub fn load_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, &candle_core::Device::Cpu)
        .with_context(|| format!("reading {}", path.display()))
}

/// Hand surface points per hand and frame computed for recorded trajectories.
pub const HAND_POINTS_PER_HAND: usize = 512;

/// Bump when the conversion of recorded trajectories changes (invalidates the caches).
const CONVERSION_VERSION: u32 = 2; // 2: with the hands' proprioception

/// Read one trajectory file as learning data. The project's recorded trajectories (`.npz` with a
/// `meta` array, what `dexdeform demos` writes) are converted with forward kinematics
/// ([`Trajectory::from_recording`]); the result is cached in `cache` (when given) under a key of the
/// file's content digest and the conversion's settings, and reused. Other `.npz` and `.safetensors`
/// files hold the learning form directly.
pub fn read_trajectory(p: &Path, cache: Option<&Path>, seed: u64) -> Result<Trajectory> {
    let what = p.display().to_string();
    if p.extension().is_some_and(|e| e == "npz") {
        let bytes = std::fs::read(p).with_context(|| format!("reading {what}"))?;
        let z = dexdeform_core::io::npz::Npz::read(&bytes).with_context(|| format!("parsing {what}"))?;
        if !z.arrays.contains_key("meta") {
            return Ok(Trajectory::from_npz(&bytes, &what)?);
        }
        let key = format!(
            "{:016x}",
            fnv(&format!(
                "frames|v{CONVERSION_VERSION}|{}|{HAND_POINTS_PER_HAND}|{seed}",
                digest_bytes(&bytes)
            ))
        );
        let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let cached = cache.map(|c| c.join(format!("frames-{stem}-{key}.npz")));
        if let Some(c) = cached.as_ref().filter(|c| c.exists()) {
            let cb = std::fs::read(c).with_context(|| format!("reading {}", c.display()))?;
            return Ok(Trajectory::from_npz(&cb, &c.display().to_string())?);
        }
        let rec = dexdeform_core::io::trajectory::Trajectory::from_npz(&bytes)
            .with_context(|| format!("reading trajectory {what}"))?;
        let t = Trajectory::from_recording(&rec, HAND_POINTS_PER_HAND, seed, &what)?;
        if let Some(c) = &cached {
            std::fs::create_dir_all(c.parent().expect("cache file has a folder"))
                .with_context(|| format!("creating the folder of {}", c.display()))?;
            crate::util::write_atomic(c, &t.to_npz())?;
            eprintln!("cached the learning frames of {what} in {}", c.display());
        }
        Ok(t)
    } else {
        Ok(Trajectory::from_tensors(&load_tensors(p)?, &what)?)
    }
}

/// The trajectories of a data folder (`*.npz` or `*.safetensors`, sorted by name; recorded
/// trajectories converted and cached in DATA/cache, see [`read_trajectory`]).
/// When the folder holds none and `synthetic > 0`, that many synthetic trajectories are made first
/// (seeded by `seed`) and written there, so the next run reads the same data.
pub fn trajectories(dir: &Path, synthetic: usize, seed: u64) -> Result<Vec<(PathBuf, Trajectory)>> {
    if synthetic == 0 {
        crate::util::ensure_input_dir(dir, "trajectory folder", "")?;
    } else {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let list = |dir: &Path| -> Result<Vec<PathBuf>> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("listing {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "npz" || e == "safetensors") && p.is_file())
            .collect();
        v.sort();
        Ok(v)
    };
    let mut files = list(dir)?;
    if files.is_empty() && synthetic > 0 {
        let cfg = SyntheticConfig::default();
        for i in 0..synthetic {
            let t = synthetic_trajectory(&cfg, &mut Pcg32::new(seed, 1000 + i as u64));
            crate::util::write_atomic(&dir.join(format!("synthetic_{i:04}.npz")), &t.to_npz())?;
        }
        eprintln!("made {synthetic} synthetic trajectories in {}", dir.display());
        files = list(dir)?;
    }
    if files.is_empty() {
        bail!(
            "{} holds no trajectories (*.npz, *.safetensors); pass --synthetic N to make some",
            dir.display()
        );
    }
    let cache = dir.join("cache");
    files
        .into_iter()
        .map(|p| {
            let t = read_trajectory(&p, Some(&cache), 0)?;
            Ok((p, t))
        })
        .collect()
}

/// Split trajectories into (train, validation): the last `fraction` of them (at least one, when
/// there are two or more) are held out.
pub fn split<T: Clone>(items: &[T], fraction: f64) -> (Vec<T>, Vec<T>) {
    if items.len() < 2 {
        return (items.to_vec(), items.to_vec());
    }
    let n_val = ((items.len() as f64 * fraction).round() as usize).clamp(1, items.len() - 1);
    let cut = items.len() - n_val;
    (items[..cut].to_vec(), items[cut..].to_vec())
}

/// 64-bit FNV-1a of a string (cache keys).
pub fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf29ce484222325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100000001b3))
}

/// FNV-1a digest of bytes, as 16 hex digits.
pub fn digest_bytes(bytes: &[u8]) -> String {
    format!("{:016x}", dexdeform_core::digest::Fnv64::default().bytes(bytes).finish())
}

/// A key naming the exact data a cache was made from: the content digest of every file, in order,
/// and a config description.
pub fn data_key(files: &[PathBuf], what: &str) -> Result<String> {
    let mut s = String::from(what);
    for f in files {
        let bytes = std::fs::read(f).with_context(|| format!("reading {} for its digest", f.display()))?;
        s.push_str(&format!("|{}", digest_bytes(&bytes)));
    }
    Ok(format!("{:016x}", fnv(&s)))
}

/// The run folder's `config.json` as a JSON object (empty when absent).
pub fn read_config(run: &Path) -> Result<serde_json::Map<String, serde_json::Value>> {
    let p = run.join("config.json");
    if !p.exists() {
        return Ok(Default::default());
    }
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
    match v {
        serde_json::Value::Object(m) => Ok(m),
        _ => bail!("{}: not a JSON object", p.display()),
    }
}

/// Set `config.json`'s entry `stage` to `value`, keeping the other stages.
pub fn write_config(run: &Path, stage: &str, value: serde_json::Value) -> Result<()> {
    let mut m = read_config(run)?;
    m.insert("version".into(), dexdeform_core::VERSION.into());
    m.insert(stage.into(), value);
    let text = serde_json::to_string_pretty(&serde_json::Value::Object(m))?;
    crate::util::write_atomic(&run.join("config.json"), text.as_bytes())
}

/// The configuration a stage recorded in `config.json`, deserialised.
pub fn stage_config<T: serde::de::DeserializeOwned>(run: &Path, stage: &str, field: &str) -> Result<T> {
    let m = read_config(run)?;
    let v = m.get(stage).and_then(|s| s.get(field)).with_context(|| {
        format!("{}: no `{stage}.{field}` (train {stage} first)", run.join("config.json").display())
    })?;
    serde_json::from_value(v.clone())
        .with_context(|| format!("{}: field `{stage}.{field}`", run.join("config.json").display()))
}
