//! Every input that made a fuzz target panic, hang or allocate past its bound
//! (`tests/fuzz-regressions/<target>/`, from `make fuzz`; see fuzz/README.md), replayed through
//! the same target bodies the AFL binary runs: each must now end in an error or a result, in
//! bounded time.

use std::time::{Duration, Instant};

use crate::common::repo;

#[path = "../../fuzz/src/targets.rs"]
mod targets;

#[test]
fn every_fuzz_finding_stays_fixed() {
    let root = repo().join("tests/fuzz-regressions");
    let mut replayed = 0;
    let mut dirs: Vec<_> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().path()).collect();
    dirs.sort();
    for dir in dirs.into_iter().filter(|d| d.is_dir()) {
        let name = dir.file_name().unwrap().to_str().unwrap().to_string();
        let f = targets::target(&name).unwrap_or_else(|| panic!("{}: no fuzz target {name}", dir.display()));
        let mut files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        for file in files {
            let t0 = Instant::now();
            f(&std::fs::read(&file).unwrap());
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "{} took {:?}",
                file.display(),
                t0.elapsed()
            );
            replayed += 1;
        }
    }
    targets::remove_scratch();
    assert!(replayed > 0, "no regression inputs under {}", root.display());
}
