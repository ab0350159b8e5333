//! The per-scene codes of a generator run and where they are kept: in memory (the default, and
//! written whole into each checkpoint), or on disk, one file per scene and version, for sets
//! whose codes do not fit in memory.
//!
//! A code file is `M2NCODE1`, the value count (u32), the code's Adam step count (i32), then the
//! raw values, the first and the second Adam moments (f32 each, little-endian), and the blake3
//! of everything before it. It is written atomically; a file that is short, of another length
//! or whose checksum differs is refused with its path.
//!
//! On disk a scene's versions are `codes/<scene key>/<iterations>.code`, named by the number
//! of iterations done when it was written. Once a checkpoint after N iterations is the run's
//! latest, each scene's versions before its newest at or before N are removed; resuming from N
//! removes the versions after N. So a run killed at any moment resumes from its latest
//! checkpoint with exactly the codes it had there.

use std::path::{Path, PathBuf};

use crate::dataset::files::write_atomic;
use crate::rng::Stream;
use crate::train::fit::{input, io, TrainError};

const MAGIC: &[u8; 8] = b"M2NCODE1";

/// One scene's code and its Adam moments.
#[derive(Clone, Debug, PartialEq)]
pub struct Code {
    pub raw: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
    steps: i32,
}

impl Code {
    /// Uniform in ±1e-4, drawn from (seed, scene).
    pub fn new(len: usize, seed: u64, scene: u64) -> Code {
        let s = Stream::new(seed, scene, 0x636f_6465, 0);
        Code {
            raw: (0..len).map(|i| (2.0 * s.uniform(i as u64) - 1.0) * 1e-4).collect(),
            m: vec![0.0; len],
            v: vec![0.0; len],
            steps: 0,
        }
    }

    /// A code with the given values and fresh Adam moments (reconstruction starts one so).
    pub fn from_raw(raw: Vec<f32>) -> Code {
        let n = raw.len();
        Code {
            raw,
            m: vec![0.0; n],
            v: vec![0.0; n],
            steps: 0,
        }
    }

    /// The planes: 2·tanh(raw).
    pub fn planes(&self) -> Vec<f32> {
        self.raw.iter().map(|r| 2.0 * r.tanh()).collect()
    }

    /// One Adam step (β 0.9, 0.999, ε 1e-8, bias-corrected) with gradient `grad` at rate `lr`.
    pub fn adam(&mut self, grad: &[f32], lr: f64) {
        assert_eq!(grad.len(), self.raw.len(), "one gradient per code value");
        self.steps += 1;
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
        let c1 = 1.0 - b1.powi(self.steps);
        let c2 = 1.0 - b2.powi(self.steps);
        for i in 0..grad.len() {
            let g = grad[i] as f64;
            let m = b1 * self.m[i] as f64 + (1.0 - b1) * g;
            let v = b2 * self.v[i] as f64 + (1.0 - b2) * g * g;
            self.m[i] = m as f32;
            self.v[i] = v as f32;
            self.raw[i] -= (lr * (m / c1) / ((v / c2).sqrt() + eps)) as f32;
        }
    }

    /// The file's bytes.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(16 + 12 * self.raw.len() + 32);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(self.raw.len() as u32).to_le_bytes());
        out.extend_from_slice(&self.steps.to_le_bytes());
        for part in [&self.raw, &self.m, &self.v] {
            for x in part.iter() {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        let sum = blake3::hash(&out);
        out.extend_from_slice(sum.as_bytes());
        out
    }

    /// Reads a code of `len` values back from `bytes` (the contents of `path`).
    pub fn decode(bytes: &[u8], len: usize, path: &Path) -> Result<Code, TrainError> {
        let want = 16 + 12 * len + 32;
        if bytes.len() < 16 || &bytes[..8] != MAGIC {
            return Err(input(path, "not a code file (no M2NCODE1 header)"));
        }
        let n = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
        if n != len || bytes.len() != want {
            return Err(input(
                path,
                format!(
                    "the code file holds {n} values in {} bytes; this run's codes have {len} values ({want} bytes)",
                    bytes.len()
                ),
            ));
        }
        let (body, sum) = bytes.split_at(want - 32);
        if blake3::hash(body).as_bytes() != sum {
            return Err(input(path, "the code file's checksum does not match its contents"));
        }
        let steps = i32::from_le_bytes(body[12..16].try_into().expect("4 bytes"));
        let floats = |k: usize| -> Vec<f32> {
            body[16 + 4 * k * len..16 + 4 * (k + 1) * len]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect()
        };
        Ok(Code {
            raw: floats(0),
            m: floats(1),
            v: floats(2),
            steps,
        })
    }

    fn read(path: &Path, len: usize) -> Result<Code, TrainError> {
        let bytes = crate::fsio::read_regular(path, (16 + 12 * len + 32) as u64 + 1).map_err(io(path))?;
        Code::decode(&bytes, len, path)
    }
}

/// Where a run keeps its codes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CodeStorage {
    Memory,
    Disk,
}

/// The codes of a run's scenes, by scene index: scene i is `keys[i]` (its name's hash).
pub struct CodeCache {
    keys: Vec<u64>,
    len: usize,
    seed: u64,
    store: Store,
    /// A view of a checkpoint ([`CodeCache::at`]), with the folder it reads: `put`, `prune`
    /// and `restore` refuse, naming it.
    read_only: Option<PathBuf>,
    /// Per value, the sum over scenes of the planes in fixed point ([`fixed`]): exact, so the
    /// running sum that `put` keeps equals a fresh count in any order, and a resumed run's
    /// mean is the killed run's to the bit.
    sums: Vec<i64>,
}

/// A plane value (|p| ≤ 2) in fixed point with 40 fraction bits; fewer than 2²² scenes of
/// them sum without overflow.
fn fixed(p: f32) -> i64 {
    (p as f64 * (1u64 << 40) as f64).round() as i64
}

enum Store {
    Memory(Vec<Code>),
    /// Scene i's versions under `dir/<key>/`; `latest[i]` is its newest one's iteration.
    Disk {
        dir: PathBuf,
        latest: Vec<Option<u64>>,
    },
    /// A read-only view of a run's codes on disk ([`CodeCache::at`]), read whole when it was
    /// made, so that the run pruning those versions later cannot take them away. The raw
    /// values only (4 bytes each); the Adam moments are not kept.
    Pinned(Vec<Vec<f32>>),
}

/// The most code values, in bytes, that a read-only view of codes on disk reads into memory
/// when it is made (2 GiB: 29,000 scenes of the plan's triplanes, 1,800 of the paper's). Past
/// it the view reads each code when asked, and a run still training can prune the version it
/// wanted: the reader then stops with the missing file named.
const PIN_LIMIT_BYTES: u64 = 2 << 30;

fn version_name(iteration: u64) -> String {
    format!("{iteration:012}.code")
}

fn key_name(key: u64) -> String {
    format!("{key:016x}")
}

/// Each scene's newest version under `dir` at or before `iteration`, if any.
fn newest_versions(dir: &Path, keys: &[u64], iteration: u64) -> Result<Vec<Option<u64>>, TrainError> {
    keys.iter()
        .map(|&k| {
            Ok(versions(&dir.join(key_name(k)))?
                .into_iter()
                .filter(|&v| v <= iteration)
                .last())
        })
        .collect()
}

impl CodeCache {
    /// Fresh codes for scenes `keys` (each from (seed, key)) in memory, or under `dir`, where
    /// the versions already there are read (a run resuming; [`CodeCache::restore`] then drops
    /// those after its checkpoint).
    pub fn new(storage: CodeStorage, dir: &Path, keys: &[u64], len: usize, seed: u64) -> Result<CodeCache, TrainError> {
        let store = match storage {
            CodeStorage::Memory => Store::Memory(keys.iter().map(|&k| Code::new(len, seed, k)).collect()),
            CodeStorage::Disk => {
                std::fs::create_dir_all(dir).map_err(io(dir))?;
                Store::Disk {
                    dir: dir.to_path_buf(),
                    latest: newest_versions(dir, keys, u64::MAX)?,
                }
            }
        };
        let mut cache = CodeCache {
            keys: keys.to_vec(),
            len,
            seed,
            store,
            read_only: None,
            sums: Vec::new(),
        };
        cache.recount()?;
        Ok(cache)
    }

    /// The codes of the checkpoint `ck` after `iteration`, for reading only (nothing is
    /// removed or created): in memory, its `codes/`; on disk, each scene's newest version at or
    /// before `iteration` under `dir`, which must exist, read now (up to [`PIN_LIMIT_BYTES`]),
    /// so that a run still training cannot prune them from under the reader.
    pub fn at(
        storage: CodeStorage,
        dir: &Path,
        keys: &[u64],
        len: usize,
        seed: u64,
        ck: &Path,
        iteration: u64,
    ) -> Result<CodeCache, TrainError> {
        let store = match storage {
            CodeStorage::Memory => {
                let d = ck.join("codes");
                Store::Memory(
                    keys.iter()
                        .map(|&k| Code::read(&d.join(format!("{}.code", key_name(k))), len))
                        .collect::<Result<_, _>>()?,
                )
            }
            CodeStorage::Disk => {
                if !dir.is_dir() {
                    return Err(input(
                        dir,
                        "the run keeps its codes on disk here, and there is no such folder (a checkpoint \
                         read away from its run folder?)",
                    ));
                }
                let latest = newest_versions(dir, keys, iteration)?;
                if keys.len() as u64 * len as u64 * 4 <= PIN_LIMIT_BYTES {
                    Store::Pinned(
                        keys.iter()
                            .zip(&latest)
                            .map(|(&key, &version)| Ok(disk_code(dir, key, version, len, seed)?.raw))
                            .collect::<Result<_, TrainError>>()?,
                    )
                } else {
                    Store::Disk {
                        dir: dir.to_path_buf(),
                        latest,
                    }
                }
            }
        };
        let folder = match storage {
            CodeStorage::Memory => ck.join("codes"),
            CodeStorage::Disk => dir.to_path_buf(),
        };
        let mut cache = CodeCache {
            keys: keys.to_vec(),
            len,
            seed,
            store,
            read_only: Some(folder),
            sums: Vec::new(),
        };
        cache.recount()?;
        Ok(cache)
    }

    /// Refuses a change to a read-only view.
    fn writable(&self, what: &str) -> Result<(), TrainError> {
        match &self.read_only {
            Some(folder) => Err(input(
                folder,
                format!("a read-only view of a run's codes cannot {what}"),
            )),
            None => Ok(()),
        }
    }

    pub fn storage(&self) -> CodeStorage {
        match self.store {
            Store::Memory(_) => CodeStorage::Memory,
            Store::Disk { .. } | Store::Pinned(_) => CodeStorage::Disk,
        }
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Scene `i`'s code.
    pub fn get(&self, i: usize) -> Result<Code, TrainError> {
        match &self.store {
            Store::Memory(c) => Ok(c[i].clone()),
            Store::Pinned(raw) => Ok(Code::from_raw(raw[i].clone())),
            Store::Disk { dir, latest } => disk_code(dir, self.keys[i], latest[i], self.len, self.seed),
        }
    }

    /// Sums every scene's planes afresh.
    fn recount(&mut self) -> Result<(), TrainError> {
        let mut sums = vec![0i64; self.len];
        for i in 0..self.len() {
            for (s, p) in sums.iter_mut().zip(self.get(i)?.planes()) {
                *s += fixed(p);
            }
        }
        self.sums = sums;
        Ok(())
    }

    /// The mean of every scene's planes (the codes as they are now).
    pub fn mean_planes(&self) -> Vec<f32> {
        let n = self.len().max(1) as f64 * (1u64 << 40) as f64;
        self.sums.iter().map(|&s| (s as f64 / n) as f32).collect()
    }

    /// Stores scene `i`'s code as it is after `iteration`.
    pub fn put(&mut self, i: usize, code: Code, iteration: u64) -> Result<(), TrainError> {
        self.writable("be written")?;
        assert_eq!(code.raw.len(), self.len, "a code of this run's length");
        let old = self.get(i)?.planes();
        for ((s, o), n) in self.sums.iter_mut().zip(old).zip(code.planes()) {
            *s += fixed(n) - fixed(o);
        }
        match &mut self.store {
            Store::Memory(c) => c[i] = code,
            Store::Pinned(_) => unreachable!("a pinned view is read-only, refused above"),
            Store::Disk { dir, latest } => {
                let d = dir.join(key_name(self.keys[i]));
                std::fs::create_dir_all(&d).map_err(io(&d))?;
                let p = d.join(version_name(iteration));
                write_atomic(&p, &code.encode()).map_err(io(&p))?;
                latest[i] = Some(iteration);
            }
        }
        Ok(())
    }

    /// What a checkpoint records of the codes, into its folder `ck`: in memory, every code
    /// (`ck/codes/<key>.code`); on disk nothing (the versions are already there).
    pub fn checkpoint(&self, ck: &Path) -> Result<(), TrainError> {
        if let Store::Memory(c) = &self.store {
            let d = ck.join("codes");
            std::fs::create_dir_all(&d).map_err(io(&d))?;
            for (code, &key) in c.iter().zip(&self.keys) {
                let p = d.join(format!("{}.code", key_name(key)));
                write_atomic(&p, &code.encode()).map_err(io(&p))?;
            }
        }
        Ok(())
    }

    /// Once the checkpoint after `iteration` is the run's latest: on disk, removes each scene's
    /// versions that it no longer needs (all before the newest at or before `iteration`).
    pub fn prune(&self, iteration: u64) -> Result<(), TrainError> {
        self.writable("prune versions")?;
        if let Store::Disk { dir, .. } = &self.store {
            for &key in &self.keys {
                let d = dir.join(key_name(key));
                let mut older = versions(&d)?;
                older.retain(|&v| v <= iteration);
                older.pop();
                for v in older {
                    let p = d.join(version_name(v));
                    std::fs::remove_file(&p).map_err(io(&p))?;
                }
            }
        }
        Ok(())
    }

    /// Back to the codes of checkpoint `ck`, written after `iteration`: in memory, read from
    /// it; on disk, each scene's newest version at or before `iteration`, later ones removed.
    pub fn restore(&mut self, ck: &Path, iteration: u64) -> Result<(), TrainError> {
        self.writable("be taken back to a checkpoint")?;
        match &mut self.store {
            Store::Pinned(_) => unreachable!("a pinned view is read-only, refused above"),
            Store::Memory(c) => {
                let d = ck.join("codes");
                for (code, &key) in c.iter_mut().zip(&self.keys) {
                    *code = Code::read(&d.join(format!("{}.code", key_name(key))), self.len)?;
                }
            }
            Store::Disk { dir, latest } => {
                for (i, &key) in self.keys.iter().enumerate() {
                    let d = dir.join(key_name(key));
                    remove_temporaries(&d)?;
                    let mut kept = None;
                    for v in versions(&d)? {
                        if v > iteration {
                            let p = d.join(version_name(v));
                            std::fs::remove_file(&p).map_err(io(&p))?;
                        } else {
                            kept = Some(v);
                        }
                    }
                    latest[i] = kept;
                }
            }
        }
        self.recount()
    }
}

/// Scene `key`'s code on disk under `dir`: its `version` (the iterations it was written
/// after), or, never written, a fresh one from (seed, key).
fn disk_code(dir: &Path, key: u64, version: Option<u64>, len: usize, seed: u64) -> Result<Code, TrainError> {
    match version {
        None => Ok(Code::new(len, seed, key)),
        Some(it) => Code::read(&dir.join(key_name(key)).join(version_name(it)), len),
    }
}

/// Removes the temporaries of writes that a killed run left in `d` (`.NAME.tmpPID`); one run
/// writes a run folder at a time.
fn remove_temporaries(d: &Path) -> Result<(), TrainError> {
    let rd = match std::fs::read_dir(d) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io(d)(e)),
    };
    for e in rd.flatten() {
        if e.file_name().to_string_lossy().starts_with('.') {
            let p = e.path();
            std::fs::remove_file(&p).map_err(io(&p))?;
        }
    }
    Ok(())
}

/// The iterations of the versions in a scene's folder (none when it does not exist yet).
fn versions(d: &Path) -> Result<Vec<u64>, TrainError> {
    let rd = match std::fs::read_dir(d) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(d)(e)),
    };
    // Only names this module writes (a temporary of a killed write, `.NAME.tmpPID`, is not a
    // version).
    let mut out: Vec<u64> = rd
        .filter_map(|e| {
            let name = e.ok()?.file_name().into_string().ok()?;
            let v: u64 = name.strip_suffix(".code")?.parse().ok()?;
            (name == version_name(v)).then_some(v)
        })
        .collect();
    out.sort_unstable();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_code_file_reads_back_exactly_and_a_damaged_one_is_refused() {
        let mut c = Code::new(5, 3, 7);
        c.adam(&[0.5, -1.0, 0.0, 2.0, 1e-3], 1e-2);
        let p = Path::new("x.code");
        let bytes = c.encode();
        assert_eq!(Code::decode(&bytes, 5, p).unwrap(), c);
        let mut bad = bytes.clone();
        bad[20] ^= 1;
        assert!(Code::decode(&bad, 5, p).unwrap_err().to_string().contains("checksum"));
        assert!(Code::decode(&bytes[..40], 5, p)
            .unwrap_err()
            .to_string()
            .contains("5 values"));
        assert!(Code::decode(&bytes, 6, p).is_err());
        assert!(Code::decode(b"garbage!", 5, p)
            .unwrap_err()
            .to_string()
            .contains("x.code"));
    }

    #[test]
    fn the_disk_cache_keeps_what_its_checkpoint_needs_and_resumes_there() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("codes");
        let mut cache = CodeCache::new(CodeStorage::Disk, &dir, &[10, 20], 4, 0).unwrap();
        let fresh = cache.get(1).unwrap();
        let step = |cache: &mut CodeCache, i: usize, it: u64| {
            let mut c = cache.get(i).unwrap();
            c.adam(&[1.0, 2.0, 3.0, 4.0], 0.1);
            cache.put(i, c, it).unwrap();
        };
        step(&mut cache, 0, 0);
        step(&mut cache, 0, 1);
        step(&mut cache, 1, 1);
        let at_1 = (cache.get(0).unwrap(), cache.get(1).unwrap());
        let mean_at_1 = cache.mean_planes();
        cache.checkpoint(tmp.path()).unwrap();
        cache.prune(1).unwrap();
        // Only iteration 1's versions are left.
        assert_eq!(versions(&dir.join(key_name(10))).unwrap(), vec![1]);
        step(&mut cache, 0, 2);
        step(&mut cache, 1, 3);
        // A write killed part-way leaves a temporary: not a version, and removed on restore.
        let tmp_file = dir.join(key_name(20)).join(".000000000004.code.tmp77");
        std::fs::write(&tmp_file, b"half").unwrap();
        assert_eq!(versions(&dir.join(key_name(20))).unwrap(), vec![1, 3]);
        assert_ne!(cache.get(0).unwrap(), at_1.0);
        // Killed after iteration 3: back to iteration 1's codes.
        cache.restore(tmp.path(), 1).unwrap();
        assert!(!tmp_file.exists());
        assert_eq!((cache.get(0).unwrap(), cache.get(1).unwrap()), at_1);
        // The running mean went back with them, to the bit (it moved in between).
        let bits = |v: Vec<f32>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(cache.mean_planes()), bits(mean_at_1.clone()));
        // A read-only view of the same checkpoint sees the same codes (their values; a view
        // keeps no Adam moments) and removes nothing.
        let view = CodeCache::at(CodeStorage::Disk, &dir, &[10, 20], 4, 0, tmp.path(), 1).unwrap();
        assert_eq!(view.get(0).unwrap().raw, at_1.0.raw);
        assert_eq!(bits(view.mean_planes()), bits(mean_at_1.clone()));
        assert_eq!(view.storage(), CodeStorage::Disk);
        // The run going on prunes the versions the view was made from: the view still reads
        // them (it read them when it was made).
        let pruned = dir.join(key_name(10)).join(version_name(1));
        let kept = std::fs::read(&pruned).unwrap();
        std::fs::remove_file(&pruned).unwrap();
        assert_eq!(view.get(0).unwrap().raw, at_1.0.raw);
        std::fs::write(&pruned, kept).unwrap();
        // And it changes nothing: writes, pruning and restoring are refused by name.
        let mut view = view;
        for e in [
            view.put(0, at_1.0.clone(), 9).unwrap_err(),
            view.prune(9).unwrap_err(),
            view.restore(tmp.path(), 1).unwrap_err(),
        ] {
            assert!(e.to_string().contains("read-only view"), "{e}");
        }
        assert!(CodeCache::at(
            CodeStorage::Disk,
            &tmp.path().join("nowhere"),
            &[10],
            4,
            0,
            tmp.path(),
            1
        )
        .is_err());
        assert_eq!(versions(&dir.join(key_name(20))).unwrap(), vec![1]);
        // Reopened (a resumed run), the cache reads the versions there.
        let reopened = CodeCache::new(CodeStorage::Disk, &dir, &[10, 20], 4, 0).unwrap();
        assert_eq!(reopened.get(0).unwrap(), at_1.0);
        // A scene never visited before the checkpoint starts fresh again.
        std::fs::remove_dir_all(&dir).unwrap();
        let mut cache = CodeCache::new(CodeStorage::Disk, &dir, &[10, 20], 4, 0).unwrap();
        step(&mut cache, 1, 5);
        cache.restore(tmp.path(), 2).unwrap();
        assert_eq!(cache.get(1).unwrap(), fresh);
    }

    #[test]
    fn the_memory_cache_round_trips_through_a_checkpoint() {
        let tmp = tempfile::tempdir().unwrap();
        let mut cache = CodeCache::new(CodeStorage::Memory, tmp.path(), &[1, 2, 3], 3, 9).unwrap();
        let mut c = cache.get(2).unwrap();
        c.adam(&[1.0, 0.0, -1.0], 0.5);
        cache.put(2, c.clone(), 0).unwrap();
        cache.checkpoint(tmp.path()).unwrap();
        let mut other = CodeCache::new(CodeStorage::Memory, tmp.path(), &[1, 2, 3], 3, 4).unwrap();
        other.restore(tmp.path(), 0).unwrap();
        assert_eq!(other.get(2).unwrap(), c);
        assert_eq!(other.get(0).unwrap(), cache.get(0).unwrap());
        // The running mean is every code's mean, and a restored cache's is the same bits.
        let fresh: Vec<f32> = (0..3)
            .map(|j| ((0..3).map(|i| cache.get(i).unwrap().planes()[j] as f64).sum::<f64>() / 3.0) as f32)
            .collect();
        for (a, b) in cache.mean_planes().iter().zip(&fresh) {
            assert!((a - b).abs() < 1e-9, "{a} {b}");
        }
        let bits = |v: Vec<f32>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(other.mean_planes()), bits(cache.mean_planes()));
        assert!(cache.mean_planes()[0].abs() > 0.01, "the stepped code moved the mean");
    }
}
