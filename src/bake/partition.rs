//! Which scenes one worker of a partitioned bake takes (`bake --partition I/N`).
//!
//! A scene's partition is a stable hash of its name (the first 8 bytes of its SHA-256, big
//! endian, modulo N), never its position in the manifest: partitions are disjoint, together
//! complete, the same on every machine and in every release, and a scene keeps its partition
//! when other scenes are added or removed (for the same N).
//!
//! `--partition auto` reads the batch engine's variables: a Slurm job array's
//! (`SLURM_ARRAY_TASK_ID`, `_COUNT`, `_MIN`, `_MAX`, `_STEP`; arrays are not always 0..N-1, so
//! the task's partition is (ID − MIN) / STEP, and shapes that do not number their tasks
//! 0..N-1 that way, such as `--array=1-4,9`, are refused) or a Kubernetes Indexed Job's
//! (`JOB_COMPLETION_INDEX` with `MESH2NERF_PARTITIONS`). Nothing is implicit: without
//! `--partition`, a bake inside an array job bakes every scene.

use sha2::Digest;

/// Worker `index` of `count` (0 ≤ index < count).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Partition {
    pub index: u32,
    pub count: u32,
}

/// Why a partition cannot be worked out.
#[derive(Debug, PartialEq, Eq, thiserror::Error)]
pub enum PartitionError {
    #[error("--partition {0:?}: expected I/N with 0 <= I < N (e.g. 0/4), or auto")]
    Syntax(String),
    #[error(
        "--partition auto: {0}; run the bake as a Slurm job array (sbatch --array=0-3), a Kubernetes \
         Indexed Job with MESH2NERF_PARTITIONS set, or give --partition I/N"
    )]
    NoEngine(String),
    #[error("--partition auto: {0}")]
    Shape(String),
}

/// The environment, as a function (tests pass a map).
pub type Env<'a> = &'a dyn Fn(&str) -> Option<String>;

impl Partition {
    /// Every scene (one worker).
    pub const ALL: Partition = Partition { index: 0, count: 1 };

    /// `I/N`.
    pub fn parse(text: &str) -> Result<Partition, PartitionError> {
        let bad = || PartitionError::Syntax(text.to_string());
        let (i, n) = text.trim().split_once('/').ok_or_else(bad)?;
        let index: u32 = i.trim().parse().map_err(|_| bad())?;
        let count: u32 = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Partition { index, count })
    }

    /// `I/N` or `auto` (read from `env`).
    pub fn from_arg(text: &str, env: Env) -> Result<Partition, PartitionError> {
        if text.trim() == "auto" {
            Partition::from_env(env)
        } else {
            Partition::parse(text)
        }
    }

    /// This task's partition, from a Slurm job array's variables or a Kubernetes Indexed Job's.
    pub fn from_env(env: Env) -> Result<Partition, PartitionError> {
        let num = |name: &str| -> Result<Option<i64>, PartitionError> {
            match env(name) {
                None => Ok(None),
                Some(v) => v
                    .trim()
                    .parse::<i64>()
                    .map(Some)
                    .map_err(|_| PartitionError::Shape(format!("{name}={v:?} is not a whole number"))),
            }
        };
        if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let need = |name: &str| -> Result<i64, PartitionError> {
                num(name)?.ok_or_else(|| PartitionError::Shape(format!("SLURM_ARRAY_TASK_ID is set but {name} is not")))
            };
            let (count, min, max) = (
                need("SLURM_ARRAY_TASK_COUNT")?,
                need("SLURM_ARRAY_TASK_MIN")?,
                need("SLURM_ARRAY_TASK_MAX")?,
            );
            // Slurm sets the step only for arrays given with one (`0-6:2`).
            let step = num("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1);
            let shape = format!("the array's tasks (ID {id}, COUNT {count}, MIN {min}, MAX {max}, STEP {step})");
            if step < 1 || count < 1 || max < min || (max - min) % step != 0 || (max - min) / step + 1 != count {
                return Err(PartitionError::Shape(format!(
                    "{shape} are not evenly spaced from MIN to MAX (an array such as --array=1-4,9), so \
                     they cannot number the partitions 0..COUNT-1; use --array=A-B or A-B:S, or give \
                     --partition I/N yourself"
                )));
            }
            if id < min || id > max || (id - min) % step != 0 {
                return Err(PartitionError::Shape(format!("{shape}: the ID is not one of them")));
            }
            return Partition::checked((id - min) / step, count, &shape);
        }
        if let Some(index) = num("JOB_COMPLETION_INDEX")? {
            let count = num("MESH2NERF_PARTITIONS")?.ok_or_else(|| {
                PartitionError::Shape(
                    "JOB_COMPLETION_INDEX is set but MESH2NERF_PARTITIONS is not (set it to the Job's \
                     completions)"
                        .into(),
                )
            })?;
            return Partition::checked(index, count, "JOB_COMPLETION_INDEX and MESH2NERF_PARTITIONS");
        }
        Err(PartitionError::NoEngine(
            "neither SLURM_ARRAY_TASK_ID nor JOB_COMPLETION_INDEX is set".into(),
        ))
    }

    fn checked(index: i64, count: i64, what: &str) -> Result<Partition, PartitionError> {
        if count < 1 || index < 0 || index >= count || count > u32::MAX as i64 {
            return Err(PartitionError::Shape(format!(
                "{what} give partition {index} of {count}, which is not one of 0..{count}"
            )));
        }
        Ok(Partition {
            index: index as u32,
            count: count as u32,
        })
    }

    /// Whether scene `name` is this worker's.
    pub fn holds(&self, name: &str) -> bool {
        partition_of(name, self.count) == self.index
    }
}

impl std::fmt::Display for Partition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// The partition of scene `name` among `count`: SHA-256 of the name, its first 8 bytes as a
/// big-endian number, modulo `count`.
pub fn partition_of(name: &str, count: u32) -> u32 {
    let d = sha2::Sha256::digest(name.as_bytes());
    let h = u64::from_be_bytes(d[..8].try_into().expect("a SHA-256 has 32 bytes"));
    (h % count.max(1) as u64) as u32
}

/// The Slurm array variables set without `--partition`: a note for the user that this task
/// bakes every scene (nothing is implicit).
pub fn unpartitioned_array_task(env: Env) -> Option<String> {
    env("SLURM_ARRAY_TASK_ID")
        .map(|id| format!("Slurm array task {id}"))
        .or_else(|| env("JOB_COMPLETION_INDEX").map(|i| format!("Kubernetes job index {i}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        move |k| m.get(k).cloned()
    }

    #[test]
    fn golden_partitions() {
        // Fixed for good: changing them moves every user's scenes to other workers.
        let got: Vec<u32> = ["car_000", "car_001", "car_002", "bunny", "kenney-sedan", "é/ü"]
            .iter()
            .map(|n| partition_of(n, 4))
            .collect();
        assert_eq!(got, GOLDEN_4);
        assert_eq!(partition_of("car_000", 1), 0);
        assert_eq!(
            partition_of("car_000", 1000),
            (u64::from_be_bytes(sha2::Sha256::digest(b"car_000")[..8].try_into().unwrap()) % 1000) as u32
        );
    }
    const GOLDEN_4: [u32; 6] = [1, 3, 0, 0, 0, 3];

    #[test]
    fn disjoint_complete_and_stable() {
        let names: Vec<String> = (0..500).map(|i| format!("scene_{i:04}")).collect();
        for n in [1u32, 2, 3, 4, 7] {
            let parts: Vec<Partition> = (0..n).map(|index| Partition { index, count: n }).collect();
            let mut sizes = vec![0usize; n as usize];
            for name in &names {
                let owners: Vec<&Partition> = parts.iter().filter(|p| p.holds(name)).collect();
                assert_eq!(owners.len(), 1, "{name} in {n} partitions");
                sizes[owners[0].index as usize] += 1;
            }
            // A hash spreads them: no partition is empty or holds more than twice its share.
            for s in &sizes {
                assert!(*s > 0 && *s <= 2 * names.len() / n as usize, "{sizes:?}");
            }
        }
        // Adding scenes moves none of the old ones.
        let before: Vec<u32> = names.iter().map(|s| partition_of(s, 4)).collect();
        let more: Vec<String> = (0..600).map(|i| format!("scene_{i:04}")).collect();
        let after: Vec<u32> = more[..500].iter().map(|s| partition_of(s, 4)).collect();
        assert_eq!(before, after);
    }

    #[test]
    fn parses_i_of_n() {
        assert_eq!(Partition::parse("0/4"), Ok(Partition { index: 0, count: 4 }));
        assert_eq!(Partition::parse(" 3/4 "), Ok(Partition { index: 3, count: 4 }));
        for bad in ["4/4", "0/0", "-1/4", "1", "a/b", "1/4/5", ""] {
            assert!(Partition::parse(bad).is_err(), "{bad}");
        }
        let none = env(&[]);
        assert_eq!(Partition::from_arg("2/3", &none), Ok(Partition { index: 2, count: 3 }));
        assert!(matches!(
            Partition::from_arg("auto", &none),
            Err(PartitionError::NoEngine(_))
        ));
    }

    #[test]
    fn slurm_array_shapes() {
        // --array=0-3
        let e = env(&[
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_MAX", "3"),
            ("SLURM_ARRAY_TASK_STEP", "1"),
        ]);
        assert_eq!(Partition::from_env(&e), Ok(Partition { index: 2, count: 4 }));
        // --array=0-6:2 (IDs 0, 2, 4, 6)
        let e = env(&[
            ("SLURM_ARRAY_TASK_ID", "4"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_MAX", "6"),
            ("SLURM_ARRAY_TASK_STEP", "2"),
        ]);
        assert_eq!(Partition::from_env(&e), Ok(Partition { index: 2, count: 4 }));
        // --array=5-7 (no step variable)
        let e = env(&[
            ("SLURM_ARRAY_TASK_ID", "7"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
            ("SLURM_ARRAY_TASK_MIN", "5"),
            ("SLURM_ARRAY_TASK_MAX", "7"),
        ]);
        assert_eq!(Partition::from_env(&e), Ok(Partition { index: 2, count: 3 }));
        // --array=1-4,9: COUNT 5, MIN 1, MAX 9, STEP 1 cannot number 0..4.
        let e = env(&[
            ("SLURM_ARRAY_TASK_ID", "9"),
            ("SLURM_ARRAY_TASK_COUNT", "5"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_MAX", "9"),
            ("SLURM_ARRAY_TASK_STEP", "1"),
        ]);
        let err = Partition::from_env(&e).unwrap_err();
        assert!(
            matches!(err, PartitionError::Shape(_)) && err.to_string().contains("1-4,9"),
            "{err}"
        );
        // A task ID that is not on the array's grid.
        let e = env(&[
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_MAX", "6"),
            ("SLURM_ARRAY_TASK_STEP", "2"),
        ]);
        assert!(Partition::from_env(&e).is_err());
        // Missing companions and junk are named.
        let e = env(&[("SLURM_ARRAY_TASK_ID", "0")]);
        assert!(Partition::from_env(&e)
            .unwrap_err()
            .to_string()
            .contains("SLURM_ARRAY_TASK_COUNT"));
        let e = env(&[("SLURM_ARRAY_TASK_ID", "x")]);
        assert!(Partition::from_env(&e).unwrap_err().to_string().contains("\"x\""));
    }

    #[test]
    fn kubernetes_indexed_job() {
        let e = env(&[("JOB_COMPLETION_INDEX", "3"), ("MESH2NERF_PARTITIONS", "8")]);
        assert_eq!(Partition::from_env(&e), Ok(Partition { index: 3, count: 8 }));
        let e = env(&[("JOB_COMPLETION_INDEX", "8"), ("MESH2NERF_PARTITIONS", "8")]);
        assert!(Partition::from_env(&e).is_err());
        let e = env(&[("JOB_COMPLETION_INDEX", "0")]);
        assert!(Partition::from_env(&e)
            .unwrap_err()
            .to_string()
            .contains("MESH2NERF_PARTITIONS"));
        assert_eq!(
            unpartitioned_array_task(&env(&[("SLURM_ARRAY_TASK_ID", "1")])).as_deref(),
            Some("Slurm array task 1")
        );
        assert_eq!(unpartitioned_array_task(&env(&[])), None);
    }
}
