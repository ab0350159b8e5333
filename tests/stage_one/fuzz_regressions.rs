//! Every input that made a fuzz target panic, hang or allocate past its bound
//! (`tests/fuzz-regressions/<target>/`, from `make fuzz`; see fuzz/README.md), replayed through
//! the same target bodies the AFL binary runs: each must now end, in bounded time, with the
//! answer `tests/fuzz-regressions/expected.json` gives for it (a text its readers' outcome
//! contains, such as the error that now refuses it), so a check that stops guarding its input
//! fails here even where a release build would not panic.

use std::time::{Duration, Instant};

use crate::common::repo;

#[path = "../../fuzz/src/targets.rs"]
mod targets;

#[test]
fn every_fuzz_finding_stays_fixed() {
    let root = repo().join("tests/fuzz-regressions");
    let expected: std::collections::BTreeMap<String, String> =
        serde_json::from_slice(&std::fs::read(root.join("expected.json")).unwrap()).unwrap();
    let mut replayed = Vec::new();
    let mut dirs: Vec<_> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().path()).collect();
    dirs.sort();
    for dir in dirs.into_iter().filter(|d| d.is_dir()) {
        let name = dir.file_name().unwrap().to_str().unwrap().to_string();
        let Some(f) = targets::target(&name) else {
            // The training manifest's target needs the library's `learn` build.
            assert!(
                name == "train_manifest" && !cfg!(feature = "learn"),
                "{}: no fuzz target {name}",
                dir.display()
            );
            replayed.extend(expected.keys().filter(|k| k.starts_with("train_manifest/")).cloned());
            continue;
        };
        let mut files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        for file in files {
            let key = format!("{name}/{}", file.file_name().unwrap().to_str().unwrap());
            let want = expected
                .get(&key)
                .unwrap_or_else(|| panic!("{key}: no expected answer in expected.json"));
            let t0 = Instant::now();
            let outcome = f(&std::fs::read(&file).unwrap()).join("\n");
            assert!(t0.elapsed() < Duration::from_secs(10), "{key} took {:?}", t0.elapsed());
            assert!(
                outcome.contains(want.as_str()),
                "{key}: wanted {want:?}, got:\n{outcome}"
            );
            replayed.push(key);
        }
    }
    targets::remove_scratch();
    let missing: Vec<&String> = expected.keys().filter(|k| !replayed.contains(k)).collect();
    assert!(
        missing.is_empty(),
        "expected.json names inputs that are not there: {missing:?}"
    );
}
