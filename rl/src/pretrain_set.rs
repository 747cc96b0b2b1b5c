//! The step-1 (PT) dataset on disk (paper §3.3, "Step 1"; docs/ARCHITECTURE.md §2): oracle episodes
//! from random starts to random goals, and for every labelled step the agent's
//! observation with the ADGenerator's description of its window.
//!
//! A dataset is a directory:
//! - `manifest.json`: the format, the [`BuildSpec`] that made it (a resume must match
//!   it), the target size and one [`ShardInfo`] per finished shard (samples, bytes,
//!   CRC-32);
//! - `shard-<5 digits>.safetensors`: `obs.<field>` `[N, ...shape]` for every policy
//!   input of the run's spec (same dtypes), `label.ids` i64 `[N, L]` (PAD-padded, EOS
//!   included), with soft targets `label.soft_ids` i64 / `label.soft_probs` f32
//!   `[N, L, K]`, and `episode` / `step` i64 `[N]` (where each sample came from).
//!
//! Shards and the manifest are written under a temporary name, fsynced and renamed,
//! so an interrupted build leaves whole shards only; a shard whose CRC does not match
//! is reported and rebuilt. Shard `i` is a pure function of the spec and `i`, so a
//! resumed build ends with the same bytes as one that ran through.
//!
//! Not here: how samples are made (the teacher's `build-dataset`) or used (the
//! learner's `pretrain`).

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use descrl_sim::obs::{Buffer, DType, FieldSpec};
use safetensors::tensor::{Dtype as StDtype, TensorView};
use serde::{Deserialize, Serialize};

pub const FORMAT: &str = "descrl-pretrain-set/1";
pub const MANIFEST: &str = "manifest.json";

#[derive(Debug, thiserror::Error)]
pub enum SetError {
    #[error("{path}: {reason}")]
    Io { path: String, reason: String },
    #[error("{path} is corrupt: {reason}")]
    Corrupt { path: String, reason: String },
    #[error("{path} does not fit: {reason}")]
    Mismatch { path: String, reason: String },
}

fn io(path: &Path, e: impl std::fmt::Display) -> SetError {
    SetError::Io {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

fn corrupt(path: &Path, reason: impl Into<String>) -> SetError {
    SetError::Corrupt {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

/// Everything that decides a shard's content: a resume must use the same.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BuildSpec {
    /// Scene split the episodes come from: train, val or test.
    pub split: String,
    /// past, future or past_future (the window the teacher described).
    pub variant: String,
    /// Windows hold k+1 frames (2k+1 for past_future).
    pub k: usize,
    /// A sample every `stride`-th step of an episode (from a random offset).
    pub stride: usize,
    pub shard_samples: usize,
    pub soft_top_k: usize,
    pub seed: u64,
    /// Label length L (the ADPredictor's `max_len`) and its vocabulary size.
    pub max_len: usize,
    pub vocab_size: usize,
    /// Envs stepped side by side while building a shard.
    pub num_envs: usize,
    /// Scenes of the split used.
    pub num_scenes: usize,
    /// CRC-32 of the ADGenerator's weights.
    pub generator_crc32: u32,
    /// The run config's `[env]` section as TOML (task, house, sensors, task config).
    pub env: String,
    /// The stored observation fields.
    pub fields: Vec<FieldSpec>,
}

/// One finished shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardInfo {
    pub index: usize,
    pub file: String,
    pub samples: usize,
    pub episodes: usize,
    pub bytes: u64,
    pub crc32: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub spec: BuildSpec,
    /// Samples asked for (the last shard may hold fewer than `shard_samples`).
    pub target_samples: usize,
    /// Finished shards, by index.
    pub shards: Vec<ShardInfo>,
}

impl Manifest {
    pub fn new(spec: BuildSpec, target_samples: usize) -> Manifest {
        Manifest {
            format: FORMAT.to_string(),
            spec,
            target_samples,
            shards: Vec::new(),
        }
    }

    /// Shards the target needs.
    pub fn shard_count(&self) -> usize {
        self.target_samples.div_ceil(self.spec.shard_samples.max(1))
    }

    /// Samples shard `index` should hold.
    pub fn samples_of(&self, index: usize) -> usize {
        let per = self.spec.shard_samples.max(1);
        (self.target_samples - index * per).min(per)
    }

    pub fn samples(&self) -> usize {
        self.shards.iter().map(|s| s.samples).sum()
    }

    /// Whether every shard the target needs is there.
    pub fn complete(&self) -> bool {
        (0..self.shard_count()).all(|i| self.shards.iter().any(|s| s.index == i))
    }

    /// Reads `dir/manifest.json`; `Ok(None)` when there is none.
    pub fn load(dir: &Path) -> Result<Option<Manifest>, SetError> {
        let path = dir.join(MANIFEST);
        if !path.exists() {
            return Ok(None);
        }
        let text = fs::read_to_string(&path).map_err(|e| io(&path, e))?;
        let m: Manifest = serde_json::from_str(&text)
            .map_err(|e| corrupt(&path, format!("not a manifest: {e}")))?;
        if m.format != FORMAT {
            return Err(SetError::Mismatch {
                path: path.display().to_string(),
                reason: format!("format `{}`, this build reads `{FORMAT}`", m.format),
            });
        }
        Ok(Some(m))
    }

    /// Writes `dir/manifest.json` atomically.
    pub fn save(&self, dir: &Path) -> Result<(), SetError> {
        let text = serde_json::to_string_pretty(self).map_err(|e| io(dir, e))?;
        write_atomic(dir, MANIFEST, text.as_bytes())
    }
}

fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<(), SetError> {
    fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let fin = dir.join(name);
    let tmp = dir.join(format!(".tmp-{name}-{}", std::process::id()));
    let mut f = File::create(&tmp).map_err(|e| io(&tmp, e))?;
    f.write_all(bytes).map_err(|e| io(&tmp, e))?;
    f.sync_all().map_err(|e| io(&tmp, e))?;
    drop(f);
    fs::rename(&tmp, &fin).map_err(|e| io(&fin, e))?;
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| io(dir, e))
}

/// One shard's samples, plain data.
#[derive(Debug, Clone, PartialEq)]
pub struct Shard {
    /// Samples N.
    pub n: usize,
    /// Label length L.
    pub max_len: usize,
    /// Soft targets per token K (0: none stored).
    pub soft_k: usize,
    /// One buffer `[N, ...shape]` per field, in the spec's order.
    pub fields: Vec<(FieldSpec, Buffer)>,
    /// `[N, L]`.
    pub ids: Vec<i64>,
    /// `[N, L, K]` each, when `soft_k > 0`.
    pub soft_ids: Vec<i64>,
    pub soft_probs: Vec<f32>,
    pub episode: Vec<i64>,
    pub step: Vec<i64>,
}

impl Shard {
    /// An empty shard for `fields`.
    pub fn new(fields: &[FieldSpec], max_len: usize, soft_k: usize) -> Shard {
        Shard {
            n: 0,
            max_len,
            soft_k,
            fields: fields
                .iter()
                .map(|f| {
                    let b = match f.dtype {
                        DType::U8 => Buffer::U8(Vec::new()),
                        DType::F32 => Buffer::F32(Vec::new()),
                        DType::I64 => Buffer::I64(Vec::new()),
                    };
                    (f.clone(), b)
                })
                .collect(),
            ids: Vec::new(),
            soft_ids: Vec::new(),
            soft_probs: Vec::new(),
            episode: Vec::new(),
            step: Vec::new(),
        }
    }

    /// Keeps the first `n` samples.
    pub fn truncate(&mut self, n: usize) {
        if n >= self.n {
            return;
        }
        for (f, b) in &mut self.fields {
            let per: usize = f.shape.iter().product();
            match b {
                Buffer::U8(v) => v.truncate(n * per),
                Buffer::F32(v) => v.truncate(n * per),
                Buffer::I64(v) => v.truncate(n * per),
            }
        }
        self.ids.truncate(n * self.max_len);
        self.soft_ids.truncate(n * self.max_len * self.soft_k);
        self.soft_probs.truncate(n * self.max_len * self.soft_k);
        self.episode.truncate(n);
        self.step.truncate(n);
        self.n = n;
    }

    /// The safetensors bytes of the shard.
    pub fn to_bytes(&self) -> Result<Vec<u8>, String> {
        let n = self.n;
        let mut owned: Vec<(String, StDtype, Vec<usize>, Vec<u8>)> = Vec::new();
        for (f, b) in &self.fields {
            let mut shape = vec![n];
            shape.extend(&f.shape);
            let (dt, bytes) = match b {
                Buffer::U8(v) => (StDtype::U8, v.clone()),
                Buffer::F32(v) => (StDtype::F32, le_bytes_f32(v)),
                Buffer::I64(v) => (StDtype::I64, le_bytes_i64(v)),
            };
            owned.push((format!("obs.{}", f.name), dt, shape, bytes));
        }
        let l = self.max_len;
        owned.push((
            "label.ids".into(),
            StDtype::I64,
            vec![n, l],
            le_bytes_i64(&self.ids),
        ));
        if self.soft_k > 0 {
            let k = self.soft_k;
            owned.push((
                "label.soft_ids".into(),
                StDtype::I64,
                vec![n, l, k],
                le_bytes_i64(&self.soft_ids),
            ));
            owned.push((
                "label.soft_probs".into(),
                StDtype::F32,
                vec![n, l, k],
                le_bytes_f32(&self.soft_probs),
            ));
        }
        owned.push((
            "episode".into(),
            StDtype::I64,
            vec![n],
            le_bytes_i64(&self.episode),
        ));
        owned.push((
            "step".into(),
            StDtype::I64,
            vec![n],
            le_bytes_i64(&self.step),
        ));
        let views = owned
            .iter()
            .map(|(name, dt, shape, bytes)| {
                TensorView::new(*dt, shape.clone(), bytes)
                    .map(|v| (name.as_str(), v))
                    .map_err(|e| format!("{name}: {e}"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        safetensors::serialize(views, None).map_err(|e| e.to_string())
    }

    /// Parses shard bytes, checking every tensor against `fields`, L and K.
    pub fn from_bytes(
        bytes: &[u8],
        fields: &[FieldSpec],
        max_len: usize,
        soft_k: usize,
    ) -> Result<Shard, String> {
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| format!("not safetensors: {e}"))?;
        let get = |name: &str, dt: StDtype, tail: &[usize]| -> Result<(usize, Vec<u8>), String> {
            let v = st.tensor(name).map_err(|_| format!("no tensor `{name}`"))?;
            if v.dtype() != dt || v.shape().len() != tail.len() + 1 || v.shape()[1..] != *tail {
                return Err(format!(
                    "`{name}` is {:?} {:?}, expected {dt:?} [N, {tail:?}]",
                    v.dtype(),
                    v.shape()
                ));
            }
            Ok((v.shape()[0], v.data().to_vec()))
        };
        let (n, ep) = get("episode", StDtype::I64, &[])?;
        let mut shard = Shard::new(fields, max_len, soft_k);
        shard.n = n;
        shard.episode = i64s(&ep);
        let check_n = |name: &str, m: usize| {
            if m == n {
                Ok(())
            } else {
                Err(format!("`{name}` has {m} samples, `episode` {n}"))
            }
        };
        let (m, step) = get("step", StDtype::I64, &[])?;
        check_n("step", m)?;
        shard.step = i64s(&step);
        let (m, ids) = get("label.ids", StDtype::I64, &[max_len])?;
        check_n("label.ids", m)?;
        shard.ids = i64s(&ids);
        if soft_k > 0 {
            let (m, si) = get("label.soft_ids", StDtype::I64, &[max_len, soft_k])?;
            check_n("label.soft_ids", m)?;
            let (m, sp) = get("label.soft_probs", StDtype::F32, &[max_len, soft_k])?;
            check_n("label.soft_probs", m)?;
            shard.soft_ids = i64s(&si);
            shard.soft_probs = f32s(&sp);
        }
        for (f, b) in &mut shard.fields {
            let name = format!("obs.{}", f.name);
            let dt = match f.dtype {
                DType::U8 => StDtype::U8,
                DType::F32 => StDtype::F32,
                DType::I64 => StDtype::I64,
            };
            let (m, data) = get(&name, dt, &f.shape)?;
            check_n(&name, m)?;
            *b = match f.dtype {
                DType::U8 => Buffer::U8(data),
                DType::F32 => Buffer::F32(f32s(&data)),
                DType::I64 => Buffer::I64(i64s(&data)),
            };
        }
        Ok(shard)
    }
}

fn le_bytes_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn le_bytes_i64(v: &[i64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn i64s(b: &[u8]) -> Vec<i64> {
    b.chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect()
}

/// The file name of shard `index`.
pub fn shard_file(index: usize) -> String {
    format!("shard-{index:05}.safetensors")
}

/// Writes shard `index` under `dir` atomically and says what was written.
pub fn write_shard(
    dir: &Path,
    index: usize,
    shard: &Shard,
    episodes: usize,
) -> Result<ShardInfo, SetError> {
    let file = shard_file(index);
    let bytes = shard.to_bytes().map_err(|e| io(&dir.join(&file), e))?;
    write_atomic(dir, &file, &bytes)?;
    Ok(ShardInfo {
        index,
        file,
        samples: shard.n,
        episodes,
        bytes: bytes.len() as u64,
        crc32: crc32fast::hash(&bytes),
    })
}

/// Reads shard `info` of the dataset in `dir`, checking its size, CRC and tensors.
pub fn read_shard(dir: &Path, spec: &BuildSpec, info: &ShardInfo) -> Result<Shard, SetError> {
    let path = dir.join(&info.file);
    let bytes = fs::read(&path).map_err(|e| io(&path, e))?;
    check_bytes(&path, &bytes, info)?;
    let shard = Shard::from_bytes(&bytes, &spec.fields, spec.max_len, spec.soft_top_k)
        .map_err(|e| corrupt(&path, e))?;
    if shard.n != info.samples {
        return Err(corrupt(
            &path,
            format!("{} samples, the manifest says {}", shard.n, info.samples),
        ));
    }
    Ok(shard)
}

fn check_bytes(path: &Path, bytes: &[u8], info: &ShardInfo) -> Result<(), SetError> {
    if bytes.len() as u64 != info.bytes {
        return Err(corrupt(
            path,
            format!("{} bytes, the manifest says {}", bytes.len(), info.bytes),
        ));
    }
    let crc = crc32fast::hash(bytes);
    if crc != info.crc32 {
        return Err(corrupt(
            path,
            format!("CRC-32 {crc:08x}, the manifest says {:08x}", info.crc32),
        ));
    }
    Ok(())
}

/// Checks a shard file's size and CRC without parsing it.
pub fn verify_shard(dir: &Path, info: &ShardInfo) -> Result<(), SetError> {
    let path = dir.join(&info.file);
    let bytes = fs::read(&path).map_err(|e| io(&path, e))?;
    check_bytes(&path, &bytes, info)
}

/// A finished dataset, read whole: its manifest and every shard, checked.
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub shards: Vec<Shard>,
}

impl Dataset {
    /// Opens a complete dataset; an incomplete one is refused (resume its build).
    pub fn open(dir: &Path) -> Result<Dataset, SetError> {
        let manifest = Manifest::load(dir)?.ok_or_else(|| SetError::Io {
            path: dir.display().to_string(),
            reason: format!("no {MANIFEST}: not a dataset from `descrl-teacher build-dataset`"),
        })?;
        if !manifest.complete() {
            return Err(SetError::Mismatch {
                path: dir.display().to_string(),
                reason: format!(
                    "{} of {} shards built; run the same build-dataset command again to finish it",
                    manifest.shards.len(),
                    manifest.shard_count()
                ),
            });
        }
        let mut infos = manifest.shards.clone();
        infos.sort_by_key(|s| s.index);
        let shards = infos
            .iter()
            .map(|s| read_shard(dir, &manifest.spec, s))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Dataset {
            dir: dir.to_path_buf(),
            manifest,
            shards,
        })
    }

    pub fn samples(&self) -> usize {
        self.shards.iter().map(|s| s.n).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fields() -> Vec<FieldSpec> {
        vec![
            FieldSpec::new("depth", &[2, 2, 1], DType::F32, false, ""),
            FieldSpec::new("rgb", &[2, 2, 3], DType::U8, false, ""),
        ]
    }

    fn spec() -> BuildSpec {
        BuildSpec {
            split: "train".into(),
            variant: "past".into(),
            k: 3,
            stride: 2,
            shard_samples: 3,
            soft_top_k: 2,
            seed: 7,
            max_len: 4,
            vocab_size: 10,
            num_envs: 2,
            num_scenes: 3,
            generator_crc32: 1,
            env: String::new(),
            fields: fields(),
        }
    }

    fn shard(n: usize) -> Shard {
        let mut s = Shard::new(&fields(), 4, 2);
        s.n = n;
        s.fields[0].1 = Buffer::F32((0..n * 4).map(|i| i as f32 * 0.5).collect());
        s.fields[1].1 = Buffer::U8((0..n * 12).map(|i| i as u8).collect());
        s.ids = (0..n * 4).map(|i| (i % 10) as i64).collect();
        s.soft_ids = (0..n * 8).map(|i| (i % 10) as i64).collect();
        s.soft_probs = (0..n * 8).map(|i| i as f32 / 10.0).collect();
        s.episode = (0..n as i64).collect();
        s.step = (0..n as i64).map(|i| i * 2).collect();
        s
    }

    #[test]
    fn a_shard_round_trips_and_a_flipped_byte_is_caught() {
        let dir = tempfile::tempdir().unwrap();
        let s = shard(3);
        let info = write_shard(dir.path(), 0, &s, 2).unwrap();
        assert_eq!(info.samples, 3);
        let back = read_shard(dir.path(), &spec(), &info).unwrap();
        assert_eq!(back, s);
        // One byte changed: the CRC refuses it, naming the file.
        let path = dir.path().join(&info.file);
        let mut bytes = fs::read(&path).unwrap();
        let at = bytes.len() - 3;
        bytes[at] ^= 0xff;
        fs::write(&path, &bytes).unwrap();
        let e = read_shard(dir.path(), &spec(), &info).unwrap_err();
        assert!(matches!(e, SetError::Corrupt { .. }), "{e}");
        assert!(e.to_string().contains("CRC-32"), "{e}");
        assert!(verify_shard(dir.path(), &info).is_err());
    }

    #[test]
    fn a_shard_with_other_fields_is_refused_by_name() {
        let s = shard(2);
        let bytes = s.to_bytes().unwrap();
        let mut other = fields();
        other[1].shape = vec![4, 4, 3];
        let e = Shard::from_bytes(&bytes, &other, 4, 2).unwrap_err();
        assert!(e.contains("obs.rgb"), "{e}");
        let e = Shard::from_bytes(&bytes, &fields(), 5, 2).unwrap_err();
        assert!(e.contains("label.ids"), "{e}");
    }

    #[test]
    fn the_manifest_counts_shards_and_an_incomplete_set_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut m = Manifest::new(spec(), 7);
        assert_eq!(m.shard_count(), 3);
        assert_eq!(
            (m.samples_of(0), m.samples_of(1), m.samples_of(2)),
            (3, 3, 1)
        );
        let s = shard(3);
        m.shards.push(write_shard(dir.path(), 0, &s, 1).unwrap());
        m.save(dir.path()).unwrap();
        assert_eq!(Manifest::load(dir.path()).unwrap().unwrap(), m);
        let e = Dataset::open(dir.path()).err().unwrap();
        assert!(e.to_string().contains("1 of 3 shards"), "{e}");
        let mut last = shard(3);
        last.truncate(1);
        m.shards.push(write_shard(dir.path(), 1, &s, 1).unwrap());
        m.shards.push(write_shard(dir.path(), 2, &last, 1).unwrap());
        m.save(dir.path()).unwrap();
        let d = Dataset::open(dir.path()).unwrap();
        assert_eq!(d.samples(), 7);
        assert_eq!(d.shards[2].episode, vec![0]);
    }
}
